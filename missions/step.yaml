# One vehicle's 1 m/s lateral step, the move real PX4 v1.16 SIH answers with 63 % in 0.5-0.9 s in
# velocity mode: it hovers at (0, 0, 5) until t = 8 s, then its reference moves east at 1 m/s for
# 10 s (a polygon with no corner blending: a velocity step). Flown in either output mode
# (`swarm demo step --profile thrust --setpoints attitude|velocity`); benchmarks/step_response.py
# measures the 63 % time from the MAVLink log.
name: step
description: one vehicle, a 1 m/s lateral step after 8 s of hover (output-mode comparison)
vehicles: [1]
graph:
  edges: []
  leader: all
formation:
  type: static
  slots: [[0.0, 0.0, 0.0]]
  yaw: 0.0
trajectory:
  type: polygon
  vertices: [[0.0, 0.0, 5.0], [20.0, 0.0, 5.0]]   # out and back: 40 m a lap
  period: 40.0                   # 1 m/s
  laps: 0.25                     # 10 m east, then rest
  blend: 0.0                     # a velocity step, not a ramp
  start_time: 8.0
controller: {horizon: 15, ts: 0.2, q: 2.0, r: 0.1, backend: qp}
limits:
  v_max: [5.0, 5.0, 3.0]
  yaw_rate_max: 1.0
  d_max: 50.0
  z_min: 0.0
  geofence: {min: [-20.0, -20.0, -0.5], max: [30.0, 20.0, 15.0]}
flight:
  takeoff_altitude: 2.5
  phases:
    - {name: step, duration: 22.0}
  end: land
simulation:
  duration: 22.0
  initial: slots
  seed: 1
