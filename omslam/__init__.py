"""omslam: RGB-D SLAM with object correspondences (ObjectMatch, CVPR 2023)."""

__version__ = "0.1.0"
