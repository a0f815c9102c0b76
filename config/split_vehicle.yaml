# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
#
# The vehicle half of one graph split over a Zenoh link (the cloud half: split_cloud.yaml).
#
#   synthetic -> resampler -> zenoh_link_out  ==== Zenoh link "main" ====>  zenoh_link_in -> ... (cloud)
#
# Run the cloud half first (it listens and subscribes), then this one:
#   roadstream run config/split_cloud.yaml &
#   roadstream run config/split_vehicle.yaml
# The link carries every batch bit for bit (binary frames with a sequence number, reliable,
# blocking congestion control), so the two halves together give exactly what one process
# gives (tests/io/test_zenoh_split.py proves it). Joined back into one graph -- each
# consumer of link.<port> fed from the input <port> of `link` below -- it is the same graph.
version: 1
vehicle: {id: car1, params: vehicle.yaml}
clock: fast
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7461"]   # the cloud half listens here
  scouting_multicast: false          # hermetic: talk only to the endpoints above
stages:
  - id: sim
    plugin: synthetic
    params: {scenario: P2, seed: 1, duration_s: 60.0}
  - id: resample
    plugin: resampler
    inputs: {suspension: sim.suspension, speed: sim.speed, gps: sim.gps}
  - id: link
    plugin: zenoh_link_out
    params: {name: main, wait_for_subscriber_s: 10.0, linger_s: 30.0}
    # every input port is carried to the cloud half under its own name
    inputs:
      estimate: resample.out
      suspension: sim.suspension
      speed: sim.speed
      gps: sim.gps
      truth: sim.truth
