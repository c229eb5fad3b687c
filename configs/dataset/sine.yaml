# LASA Sine (Figure 4.1c, Table 4.4).
name: sine
