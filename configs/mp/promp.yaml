# Probabilistic Movement Primitive (thesis 2.1.2): conditioning on a via point updates the weight
# distribution, so an out-of-distribution via point can deform the whole shape (Figure 4.4).
name: promp
n_basis: 20  # radial basis functions per dof, learned from the demonstrations
