# Four vehicles fly to the opposite corners of a square: every pair's path crosses the centre.
# The stalled-commander flight's mission (tests/test_held_setpoint.py).
name: crossing4
description: four vehicles swap corners through the centre of an 8 m square at 4 m
vehicles:
  - {id: 1, initial: [-4.0, -4.0, 0.0]}
  - {id: 2, initial: [4.0, -4.0, 0.0]}
  - {id: 3, initial: [4.0, 4.0, 0.0]}
  - {id: 4, initial: [-4.0, 4.0, 0.0]}
graph:
  topology: ring
  leader: all
formation:
  type: static
  slots: [[4.0, 4.0, 0.0], [-4.0, 4.0, 0.0], [-4.0, -4.0, 0.0], [4.0, -4.0, 0.0]]
  yaw: 0.0
trajectory:
  type: hover
  point: [0.0, 0.0, 4.0]
controller: {horizon: 15, ts: 0.2, q: 2.0, r: 0.1, backend: qp}
limits:
  v_max: [3.0, 3.0, 2.0]
  yaw_rate_max: 1.0
  d_max: 50.0
  d_min: 1.0
  z_min: 0.0
  geofence: {min: [-20.0, -20.0, -0.5], max: [20.0, 20.0, 15.0]}
flight:
  takeoff_altitude: 4.0
  phases:
    - {name: cross, duration: 14.0}
  end: land
failsafe:
  telemetry_timeout: 0.5
  predict_time: 0.5
  lost_timeout: 2.0
  connect_timeout: 10.0
