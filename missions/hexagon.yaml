# Scenario 1 of the paper (Sec. IV): six vehicles climb from random ground positions to a static
# hexagon at z = 10 m (eq. 30), graph of eq. 29, every vehicle pinned to its own slot.
# Values marked "chosen" are not in the paper; the README ("Missions") explains each choice.
name: hexagon
description: Paper scenario 1 - static hexagon (eq. 30) at 10 m from random ground positions
vehicles: [1, 2, 3, 4, 5, 6]     # MAVLink system ids (PX4 SITL instance i has sysid i + 1)
graph:
  topology: paper6               # eq. 29: each vehicle linked to the three of the other parity
  leader: all                    # all pinned: each vehicle tracks its own slot (Q on all of them)
formation:
  type: static
  slots:                         # eq. 30, offsets from the trajectory point (0, 0, 10)
    - [-2.0,  0.0,   0.0]
    - [-1.0,  1.732, 0.0]
    - [ 1.0,  1.732, 0.0]
    - [ 2.0,  0.0,   0.0]
    - [ 1.0, -1.732, 0.0]
    - [-1.0, -1.732, 0.0]
  yaw: 0.0                       # identity attitude (eq. 30: real part 1, vector part 0)
trajectory:
  type: hover
  point: [0.0, 0.0, 10.0]        # the paper's altitude z = 10 m (ENU up)
controller:                      # paper: Q = 2 I, R = 0.1 I, Ts = 0.2 s, H = 15
  horizon: 15
  ts: 0.2
  q: 2.0
  r: 0.1
  formation_weight: 1.0          # chosen: gamma = 1 (the paper weights L without a factor)
  input_cost: deviation          # u_ref = 0 here, so identical to the paper's u^T R u
  backend: qp
limits:
  v_max: [5.0, 5.0, 3.0]         # chosen: typical PX4 multirotor limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP)
  yaw_rate_max: 1.0              # chosen, rad/s
  tilt_rate_max: 0.0             # multirotor: the autopilot tilts itself to make v
  d_max: 50.0                    # paper: communication range 50 m
  d_min: 1.0                     # chosen: 1 m separation (hexagon neighbours are 2 m apart)
  z_min: 0.0                     # the ground (vehicles start on it)
  geofence: {min: [-30.0, -30.0, -0.5], max: [30.0, 30.0, 30.0]}   # chosen
flight:
  takeoff_altitude: 2.5          # chosen: PX4's MIS_TAKEOFF_ALT default
  phases:
    - {name: form_hexagon, until_converged: true, tolerance: 0.001, hold: 2.0, timeout: 60.0}
    - {name: hold, duration: 10.0}
  end: land
failsafe:
  stale_telemetry: drop
  vehicle_lost: drop
  geofence: land
  low_battery: rtl
  solver_failure: hold
  deadline_miss: hold
simulation:
  duration: 20.0                 # chosen: 100 ticks (the paper converges in 40)
  seed: 1
  initial: ground_random         # paper: "random initial positions" on the ground (z = 0)
  area: [[-5.0, -5.0], [5.0, 5.0]]   # chosen: a 10 m x 10 m take-off area around the centre
  min_separation: 1.5            # chosen: start positions at least 1.5 m apart
metrics:
  converge_tolerance: 0.001      # paper: converged when ||e||_2 <= 1e-3 m
  settle_tolerance: 0.1
  steady_window: 10
