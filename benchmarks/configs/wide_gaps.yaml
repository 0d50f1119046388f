# The edge-decision settings measured for wide gaps (BENCHMARKS.md, 2026-12-17, evening): weak
# odometry and every bridge checked instead of linking, joins refused where their edges carry under
# 67 % of the evidence or the frames around them see the placement's points in empty space.
# Not the default: it unregisters 6 of 15 keyframes of the oscillating 1 Hz sweep (weak, right odometry).
graph:
  odometry_link_min_inliers: 20
  bridges_link: false
  join_min_share: 0.67
  join_contradicted_share: 0.25
