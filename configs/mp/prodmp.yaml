# Probabilistic Dynamic Movement Primitive (Li et al., RA-L 2023): a Gaussian over the forcing weights and goal
# of a critically damped DMP, decoded in closed form from the demonstrations' mean initial state.
name: prodmp
n_basis: 20  # forcing basis functions per dof (plus the goal), learned from the demonstrations
