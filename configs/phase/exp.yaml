# psi_3 = 1 - exp(-alpha (t - t_o)), Eqs. (3.17)-(3.18): fast start, slows down towards the goal;
# alpha_s = ln 100.
name: exp
