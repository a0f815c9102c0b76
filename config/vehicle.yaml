# Quarter-car parameters (Qian et al. 2024, Table 2). kt is missing from the paper: 200 000 N/m.
# The force law is Eq. 3-5 as printed (roadstream/kernels/force_law.py):
#   spring  Fs(d) = ks_l d + ks_n d^3                       d = zs - zu (stroke, extension positive)
#   damper  Fd(v) = cs_l v + cs_a |v| + cs_n sqrt|v| sgn v  v = zs' - zu' (stroke rate, rebound positive)
# so cs_a > 0 is the usual damper, stiffer in rebound (cs_l + cs_a) than in compression (cs_l - cs_a).
# A car with the opposite asymmetry has cs_a < 0. Measured curves may replace the spring or the
# damper: see config/vehicle_curves.example.yaml. Only the ratios to the masses matter to the
# estimators, and the stages identify them from the accelerations (identify_s, docs/identification.md).
ms: 400.0      # sprung mass, kg
mu: 70.0       # unsprung mass, kg
ks_l: 15680.0  # linear suspension stiffness, N/m
ks_n: 1568.0   # cubic suspension stiffness, N/m^3
cs_l: 1780.0   # linear damping, N s/m
cs_n: 100.0    # square-root (nonlinear) damping, N (s/m)^0.5
cs_a: 1000.0   # asymmetric damping, N s/m (Eq. 3: + cs_a |v|)
kt: 200000.0   # tyre stiffness, N/m
