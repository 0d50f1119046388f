"""Pipeline stages over a sequence: cached features and pair results, ``omslam run``, ``omslam pairs``."""
