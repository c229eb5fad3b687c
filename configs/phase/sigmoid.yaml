# psi_2, Eqs. (3.15)-(3.16): smooth, slows down towards the goal; alpha_s = ln 199.
name: sigmoid
