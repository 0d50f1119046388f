"""The sequence back end: pair selection, loop-closure filters, the GTSAM pose graph."""
