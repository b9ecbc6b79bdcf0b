# A short 4-vehicle mission for the runner's fault tests: a 2 m square at 4 m, held 8 s.
name: quick_square4
description: four vehicles form a 2 m square at 4 m and hold it
vehicles: [1, 2, 3, 4]
graph:
  topology: ring
  leader: all
formation:
  type: static
  slots: [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]
  yaw: 0.0
trajectory:
  type: hover
  point: [0.0, 0.0, 4.0]
controller: {horizon: 15, ts: 0.2, q: 2.0, r: 0.1, backend: qp}
limits:
  v_max: [3.0, 3.0, 2.0]
  yaw_rate_max: 1.0
  d_max: 50.0
  d_min: 0.8
  z_min: 0.0
  geofence: {min: [-20.0, -20.0, -0.5], max: [20.0, 20.0, 15.0]}
flight:
  takeoff_altitude: 2.5
  phases:
    - {name: form, duration: 8.0}
  end: land
failsafe:
  telemetry_timeout: 0.5
  predict_time: 0.5
  lost_timeout: 2.0
  connect_timeout: 10.0
simulation:
  initial: ground_random
  area: [[-4.0, -4.0], [4.0, 4.0]]
  min_separation: 1.5
  seed: 3
