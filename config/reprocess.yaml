# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
# Offline reprocessing with the smoother: a recording in, causal estimates AND the square-root cubature
# RTS smoother's (non-causal, offline quality: in-band R^2 0.99+ where the causal chain gets 0.95-0.98,
# docs/RESULTS.md) out; the segments (IRI, class) are cut from the smoothed road.
#   roadstream replay drive.mcap --out est.mcap --graph config/reprocess.yaml
# The smoother's output is lag_s (20 s) behind its input; it costs ~0.3 ms per sample (~30x real time).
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
    params: {mode: fusion}
    inputs: {in: pasckf.out}
  - id: smooth
    plugin: smoother
    params: {lag_s: 20.0}   # Q per sample from the NARX's class (narx_gq)
    inputs: {in: arbiter.out}
  - id: segments
    plugin: segments
    params: {elevation_column: smoother_elevation}
    inputs: {in: smooth.out}
  - id: record
    plugin: mcap_sink
    params: {path: ../out/reprocess.mcap}
    inputs: {estimate: smooth.out, segments: segments.out, truth: source.truth}
