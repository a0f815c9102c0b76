# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
# The main job: the synthetic vehicle on the joint road A-B-D-C-E through the full estimator
# chain, recorded to MCAP and published on Zenoh (peer mode, loopback only, no scouting).
#   roadstream run config/live.yaml            # live, paced at 100 Hz
#   roadstream run config/live.yaml --fast     # as fast as possible (what `make demo` does)
version: 1
vehicle: {id: demo-car, params: vehicle.yaml}
clock: realtime
batch: {live_ms: 10, replay_samples: 1000}
zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
  scouting_multicast: false
  status_period_s: 1.0
  # the hot-swap queryable .../control: off. On, it needs mutual TLS and an ACL (docs/SECURITY.md):
  #   roadstream run config/live.yaml --tls-ca ca.pem --tls-cert car.pem --tls-key car.key
  #       --acl config/security/acl_vehicle.json5   (and tls/ endpoints above)
  control: false
stages:
  - id: vehicle
    plugin: synthetic
    params: {scenario: P2, seed: 1}
  - id: align
    plugin: resampler
    # live: never wait for the 10 Hz GPS (it would hold every estimate back ~100 ms); between fixes
    # the last position is held (<= 1 m at 36 km/h). Replay waits and interpolates.
    params: {gps_timeout_s: 0.0}
    inputs: {suspension: vehicle.suspension, speed: vehicle.speed, gps: vehicle.gps}
  - id: narx
    plugin: narx
    inputs: {in: align.out}
  - id: pasckf
    plugin: pasckf
    params: {}   # R: sigma_acc 0.03 a priori, then the sensor noise identified from the data (sigma_acc_auto)
    inputs: {in: narx.out}
  - id: arbiter
    plugin: arbiter
    params: {mode: fusion}   # ours, calibrated per class; 'paper' is Sect. 4.2 as published (docs/RESULTS.md)
    inputs: {in: pasckf.out}
  - id: publish
    plugin: zenoh_sink
    # the estimates leave first, straight after the arbiter: segment analysis and the MCAP sink run after
    # the put, not before it (one 10 ms tick's latency, docs/BENCHMARKS.md)
    inputs: {estimate: arbiter.out}
  - id: segments
    plugin: segments
    # IRI and class from the PASCKF's road (in-band gain ~1, and it knows the car: segment IRI error
    # median 0.8 % vs 3.7 % for the fused estimate, docs/RESULTS.md; needs vehicle.yaml to be right)
    params: {length_m: 100.0, elevation_column: elevation}   # the fused road: segment IRI error <= 2.5 % on P1-P6 (PASCKF: 16 % on P4)
    inputs: {in: arbiter.out}
  - id: record
    plugin: mcap_sink
    params: {path: ../out/demo.mcap}
    inputs: {estimate: arbiter.out, segments: segments.out, truth: vehicle.truth,
             suspension: vehicle.suspension, speed: vehicle.speed, gps: vehicle.gps}
  - id: publish_segments
    plugin: zenoh_sink
    inputs: {segments: segments.out}
