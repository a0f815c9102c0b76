# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
# Offline reprocessing: an MCAP recording of the v1 input contract in, estimates out.
#   roadstream replay drive.mcap --out est.mcap     (sets the source's and sink's paths)
version: 1
vehicle: {id: replay, params: vehicle.yaml}
clock: fast
batch: {live_ms: 10, replay_samples: 2000}
stages:
  - id: source
    plugin: recording
    params: {path: ../out/demo.mcap}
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
    params: {mode: fusion}   # ours, calibrated per class; 'paper' is Sect. 4.2 as published (docs/RESULTS.md)
    inputs: {in: pasckf.out}
  - id: segments
    plugin: segments
    params: {elevation_column: elevation}   # IRI from the fused road (see config/live.yaml)
    inputs: {in: arbiter.out}
  - id: record
    plugin: mcap_sink
    params: {path: ../out/replay.mcap}
    inputs: {estimate: arbiter.out, segments: segments.out, truth: source.truth}
