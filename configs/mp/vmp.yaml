# Via-points Movement Primitive (thesis 2.1.3): a via point inside the demonstrations' 95% region conditions
# the shape f; one outside bends the elementary trajectory h and keeps the shape (Figure 4.5).
name: vmp
n_basis: 20  # radial basis functions per dof, learned from the demonstrations
