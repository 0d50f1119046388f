"""``omslam synth``: synthetic RGB-D rooms with furniture, exact ground truth and object annotations."""
