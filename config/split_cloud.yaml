# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
#
# The cloud half of one graph split over a Zenoh link (the vehicle half: split_vehicle.yaml).
#
#   (vehicle) ... ==== Zenoh link "main" ====> zenoh_link_in -> segments -> mcap_sink
#
# Start this half first: it listens, subscribes to roadstream/@v1/vehicle/car1/link/main and
# ends when the vehicle half sends its end frame. Until the estimator stages land, the
# segment analysis runs on the resampled suspension deflection as a stand-in profile; the
# full chain will read `link.estimate -> narx -> pasckf -> arbiter -> segments`.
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
  - id: seg
    plugin: segments
    params: {elevation_column: deflection, uncertainty_draws: 0}
    inputs: {in: link.estimate}
  - id: rec
    plugin: mcap_sink
    params: {path: ../out/split_cloud.mcap}
    inputs:
      segments: seg.out
      suspension: link.suspension
      speed: link.speed
      gps: link.gps
      truth: link.truth
