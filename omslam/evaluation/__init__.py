"""Trajectory evaluation: association, alignment, ATE/RPE, reports (agrees with evo and the TUM tools)."""
