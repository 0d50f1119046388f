"""The furniture classes of ObjectMatch (Scan2CAD's 9 ShapeNet categories) and the symmetry labels,
in the order the networks' outputs index them."""

CLASSES = ("bathtub", "bed", "bin", "bookcase", "cabinet", "chair", "display", "sofa", "table")
SYMMETRIES = ("none", "2-fold", "4-fold", "infinite")
