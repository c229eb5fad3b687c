# psi_1 = min(alpha (t - t_o), 1), Eqs. (3.13)-(3.14): constant progress rate until the goal; alpha_s = 1.
name: relu
