# LASA Angle (Figure 4.1b, Table 4.3).
name: angle
