"""Pairwise registration: lifting matches to 3D, Kabsch filtering, Gauss-Newton/LM, ICP."""
