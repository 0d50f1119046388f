# The edge-decision settings measured for wide gaps beyond the defaults (BENCHMARKS.md,
# 2026-12-17, evening and night): a join's placement also checked against the free space of the
# frames around it. Not the default: on weak SIFT chains it refuses right joins (a synthetic walk
# with forced odometry failures: 17 of 30 keyframes registered instead of 22), and on the 0.5 Hz
# synthetic walk it passed a bridge 179 deg off once (0 of 20 frame pairs) before refusing it.
graph:
  join_contradicted_share: 0.25
