# A vehicle file with measured curves (roadstream.physics.vehicle.VehicleParams):
# the damper as a dyno sheet, force magnitude (N) against stroke-rate magnitude (m/s) for rebound
# (extension) and for compression; the spring as force (N, relative to the static load) against
# stroke (m, from the static ride height, extension positive). Force is linear between nodes and
# extrapolated with the end segments; nodes must increase and forces must not decrease.
# The parametric fields stay for what needs a linear car (natural frequencies, the filter's Q):
# set ks_l / cs_l near the curves' slopes at 0.
ms: 400.0
mu: 70.0
ks_l: 15680.0
ks_n: 0.0
cs_l: 1780.0
cs_n: 0.0
cs_a: 0.0
kt: 200000.0
damper_curve:
  rebound:     [[0.05, 220], [0.1, 420], [0.3, 700], [0.6, 1000], [1.2, 1500]]
  compression: [[0.05, 80], [0.1, 150], [0.3, 250], [0.6, 350], [1.2, 520]]
spring_curve: [[-0.10, -1700], [-0.05, -800], [0.0, 0.0], [0.05, 760], [0.10, 1600]]
