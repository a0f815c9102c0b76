# Quarter-car parameters (Qian et al. 2024, Table 2). kt is missing from the paper: 200 000 N/m.
ms: 400.0      # sprung mass, kg
mu: 70.0       # unsprung mass, kg
ks_l: 15680.0  # linear suspension stiffness, N/m
ks_n: 1568.0   # cubic suspension stiffness, N/m^3
cs_l: 1780.0   # linear damping, N s/m
cs_n: 100.0    # square-root (nonlinear) damping, N (s/m)^0.5
cs_a: 1000.0   # asymmetric damping, N s/m
kt: 200000.0   # tyre stiffness, N/m
