# The hand-made l-shape (Figure 4.1a): more demonstrations and a larger spread than LASA (Table 4.1).
name: lshape
