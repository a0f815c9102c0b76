# yaml-language-server: $schema=../roadstream/schemas/graph.schema.json
# One fleet vehicle: synthetic car -> resampler -> estimate -> segments -> Zenoh (+ GeoJSON file).
# Run an aggregator first:   roadstream fleet --db out/fleet/map.sqlite --listen tcp/127.0.0.1:7447
# then:                      roadstream run config/fleet_vehicle.yaml --vehicle-id car1
# The estimator chain is the real one (narx -> pasckf -> arbiter in fusion mode). To test the map's
# fusion alone, replace those three stages by `truth_standin` (the truth road plus an emulated error).
version: 1
clock: fast
batch: {replay_samples: 1000}
vehicle:
  id: car1
  params: vehicle.yaml
  # the car identified on this vehicle's earlier drives (the `store` stage below writes it): a run starts on
  # it when it exists, so only a vehicle's very first drive spends identify_s on the generic vehicle file.
  # One file per vehicle: change it with --vehicle-id, as the map's paths.
  start_from: ../out/fleet/car1.vehicle.yaml
zenoh:
  mode: peer
  connect: ["tcp/127.0.0.1:7447"]
  scouting_multicast: false
  status_period_s: 0
  control: false
stages:
  - id: car
    plugin: synthetic
    params: {route: "A:300,B:400,C:500,D:400,C:200,B:200", speed_kmh: 45, seed: 1, road_seed: 7}
  - id: grid
    plugin: resampler
    inputs: {suspension: car.suspension, speed: car.speed, gps: car.gps}
  - id: narx
    plugin: narx
    inputs: {in: grid.out}
  - id: pasckf
    plugin: pasckf
    params: {}   # R: sigma_acc 0.03 a priori, then the sensor noise identified from the data (sigma_acc_auto)
    inputs: {in: narx.out}
  - id: store
    plugin: vehicle_store
    params: {path: ../out/fleet/car1.vehicle.yaml}
    inputs: {in: pasckf.out}
  - id: estimate
    plugin: arbiter
    params: {mode: fusion}
    inputs: {in: pasckf.out}
  - id: segments
    plugin: segments
    params: {elevation_column: elevation}   # IRI from the fused road (the Eq. 5 inverse with the identified car)
    inputs: {in: estimate.out}
  - id: publish
    plugin: zenoh_sink
    params: {topics: ["/segments"]}
    inputs: {segments: segments.out}
  - id: map
    plugin: geojson_sink
    params: {path: ../out/fleet/car1.geojson, mcap_path: ../out/fleet/car1.map.mcap}
    inputs: {segments: segments.out}
