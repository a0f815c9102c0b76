# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
#
# The cloud half of one graph split over a Zenoh link (the vehicle half: split_vehicle.yaml).
#
#   (vehicle) ... ==== Zenoh link "main" ====> zenoh_link_in -> narx -> pasckf -> arbiter -> segments -> mcap_sink
#
# Start this half first: it listens, subscribes to roadstream/@v1/vehicle/car1/link/main and
# ends when the vehicle half sends its end frame.
version: 1
vehicle: {id: car1, params: vehicle.yaml}
clock: fast
zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7461"]
  scouting_multicast: false
  # the vehicle half owns roadstream/@v1/vehicle/car1/{status,control}; this half stays off them
  status_period_s: 0
  control: false
stages:
  - id: link
    plugin: zenoh_link_in
    params:
      name: main
      ports: {estimate: road_estimate, suspension: suspension, speed: speed, gps: gps, truth: truth}
      idle_timeout_s: 0      # end only on the vehicle's end frame
      on_gap: fail           # a lost frame would make the halves differ from one process: stop
  - id: narx
    plugin: narx
    inputs: {in: link.estimate}
  - id: pasckf
    plugin: pasckf
    params: {}   # R: sigma_acc 0.03 a priori, then the sensor noise identified from the data (sigma_acc_auto)
    inputs: {in: narx.out}
  - id: arbiter
    plugin: arbiter
    params: {mode: paper}
    inputs: {in: pasckf.out}
  - id: seg
    plugin: segments
    params: {length_m: 100.0}
    inputs: {in: arbiter.out}
  - id: rec
    plugin: mcap_sink
    params: {path: ../out/split_cloud.mcap}
    inputs:
      estimate: arbiter.out
      segments: seg.out
      suspension: link.suspension
      speed: link.speed
      gps: link.gps
      truth: link.truth
