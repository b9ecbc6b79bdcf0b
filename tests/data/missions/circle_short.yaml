# A short dynamic circle for the distributed flight test (tests/test_agent_flight.py): the
# paper's scenario 3 (missions/dynamic_circle.yaml: virtual leader climbing at 1 m/s, circle of
# time-varying diameter, 0.25 rad/s) with an until_converged phase first, so one flight checks
# both of the ground station's decisions: the common mission epoch (a moving reference) and an
# until_converged phase ended for every agent at once. 30 s of circle instead of 183.
name: circle_short
description: scenario 3 shortened, with a formation phase first
vehicles: [1, 2, 3, 4, 5, 6]
graph:
  topology: ring                 # chosen: followers linked to their two circle neighbours
  leader: all                    # the virtual leader q0 pins every follower
formation:
  type: circle
  # chosen: A(t) = 6 + 2 sin(2 pi t / 40) m (diameter between 4 and 8 m, period 40 s);
  # neighbours stay >= 2 m apart (A/2 at the smallest diameter).
  diameter: {mean: 6.0, amplitude: 2.0, period: 40.0}
  rate: 0.25                     # paper: theta_i(t) = 0.25 t - 2 pi (i-1)/n
  # phase defaults to 2 pi (i-1)/n (subtracted, as in the paper's formula)
  z_offset: 0.0                  # at the leader's altitude
  yaw: 0.0                       # paper: attitude angles [0 0 0]
trajectory:
  type: climb
  start: [0.0, 0.0, 5.0]         # chosen: the virtual leader starts 5 m above the centre
  velocity: [0.0, 0.0, 1.0]      # paper: v_z = 1 m/s
  # no z_max: climbs for the whole run (the paper's 916 iterations end near 188 m)
controller:
  horizon: 15
  ts: 0.2
  q: 2.0
  r: 0.1
  formation_weight: 1.0
  input_cost: deviation
  backend: qp
limits:
  v_max: [5.0, 5.0, 3.0]
  yaw_rate_max: 1.0
  tilt_rate_max: 0.0
  d_max: 50.0                    # paper
  d_min: 1.0                     # chosen
  z_min: 0.0
  geofence: {min: [-30.0, -30.0, -0.5], max: [30.0, 30.0, 250.0]}
flight:
  takeoff_altitude: 2.5
  phases:
    - {name: form_circle, until_converged: true, tolerance: 0.05, hold: 1.0, timeout: 30.0}
    - {name: circle, duration: 30.0}
  end: land
failsafe:
  stale_telemetry: drop
  vehicle_lost: drop
  geofence: land
  low_battery: rtl
  solver_failure: hold
  deadline_miss: hold
simulation:
  duration: 40.0
  seed: 3
  initial: ground_random         # paper: "from their random initial positions"
  area: [[-5.0, -5.0], [5.0, 5.0]]
  min_separation: 1.5
metrics:
  converge_tolerance: 0.001
  settle_tolerance: 0.1
  steady_window: 10
