# LASA Bended Line (Figure 4.1d, Table 4.2).
name: bendedline
