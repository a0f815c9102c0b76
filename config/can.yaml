# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
# The full chain on a CAN log decoded with config/vehicle.dbc.
#   roadstream simulate --scenario P2 --out drive.asc      # a synthetic drive as a CAN log
#   roadstream replay drive.asc --out est.mcap --graph config/can.yaml
# For a live bus, replace the source with plugin can_bus (params: interface, channel, bitrate).
version: 1
vehicle: {id: can-car, params: vehicle.yaml}
clock: fast
batch: {live_ms: 10, replay_samples: 2000}
stages:
  - id: source
    plugin: can_source
    params: {path: ../out/drive.asc, dbc: vehicle.dbc}
  - id: align
    plugin: resampler
    inputs: {suspension: source.suspension, speed: source.speed, gps: source.gps}
  - id: narx
    plugin: narx
    inputs: {in: align.out}
  - id: pasckf
    plugin: pasckf
    params: {}   # R: sigma_acc 0.03 a priori, then the sensor noise identified from the data (sigma_acc_auto)
    inputs: {in: narx.out}
  - id: arbiter
    plugin: arbiter
    inputs: {in: pasckf.out}
  - id: segments
    plugin: segments
    inputs: {in: arbiter.out}
  - id: record
    plugin: mcap_sink
    params: {path: ../out/can.mcap}
    inputs: {estimate: arbiter.out, segments: segments.out}
