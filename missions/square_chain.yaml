# Scenario 2 of the paper (Sec. IV): leader-follower tracking of a square trajectory with a
# static chain formation; vehicle 1 leads (the only pinned vehicle), the square takes 100 s.
# The paper gives neither the square's size nor the chain spacing nor the corner handling:
# every value marked "chosen" is explained in the README ("Missions").
name: square_chain
description: Paper scenario 2 - leader-follower square (100 s) with a chain formation
vehicles: [1, 2, 3, 4, 5, 6]
graph:
  topology: chain                # 1 - 2 - 3 - 4 - 5 - 6 (a chain-like formation)
  leader: 1                      # vehicle 1 leads: only it tracks the trajectory (pinned);
                                 # the followers only see their chain neighbours (Laplacian term)
formation:
  type: static
  # chosen: 2 m spacing along world -x behind the leader (twice d_min, well inside d_max);
  # slots are world-fixed, so the chain keeps its orientation in space along all four sides.
  slots:
    - [  0.0, 0.0, 0.0]
    - [ -2.0, 0.0, 0.0]
    - [ -4.0, 0.0, 0.0]
    - [ -6.0, 0.0, 0.0]
    - [ -8.0, 0.0, 0.0]
    - [-10.0, 0.0, 0.0]
  yaw: 0.0                       # level, constant heading
trajectory:
  type: polygon
  square: {corner: [0.0, 0.0], side: 20.0, z: 10.0}   # chosen: 20 m side at the paper's 10 m
  period: 100.0                  # paper: the square is completed in 100 s (0.8 m/s cruise)
  laps: 1
  # chosen: corners (and start/stop) blended by a 4 s moving average of the sharp square, so
  # the reference velocity is continuous (|a| <= 0.28 m/s^2 at the corners, 0.2 at start/stop)
  # and the feed-forward never asks for a velocity step; the corner is cut by ~0.57 m (0.8 * 4 / 8 * sqrt 2).
  blend: 4.0
  start_time: 5.0                # chosen: hover 5 s in formation before the leader moves
controller:
  horizon: 15
  ts: 0.2
  q: 2.0
  r: 0.1
  # chosen: gamma = 8. The followers see only their neighbours, so a velocity error they share is
  # corrected only through the chain's slowest mode; 8 stiffens it (docs/missions.md).
  formation_weight: 8.0
  input_cost: deviation          # feed-forward of the reference twist (removes tracking lag)
  backend: qp
  # chosen: vehicle agents (`swarm demo --distributed`) run three Jacobi sweeps a tick, so a
  # follower hears of its neighbours' plans of the same tick (docs/distributed.md); the central
  # problem ignores it
  sweeps: 3
limits:
  v_max: [5.0, 5.0, 3.0]
  yaw_rate_max: 1.0
  tilt_rate_max: 0.0
  d_max: 50.0                    # paper
  d_min: 1.0                     # chosen
  z_min: 0.0
  geofence: {min: [-30.0, -30.0, -0.5], max: [40.0, 40.0, 30.0]}
flight:
  takeoff_altitude: 10.0         # chosen: take off to the square's altitude
  phases:
    - {name: form_chain, until_converged: true, tolerance: 0.05, hold: 2.0, timeout: 60.0}
    - {name: square, duration: 143.6}
  end: land
failsafe:
  stale_telemetry: drop
  vehicle_lost: drop
  geofence: land
  low_battery: rtl
  solver_failure: hold
  deadline_miss: hold
simulation:
  duration: 143.6                # the paper's 718 iterations x 0.2 s
  seed: 2
  initial: slots                 # chosen: hovering at the chain slots at t = 0 ...
  perturbation: 0.5              # ... each axis off by up to 0.5 m (seeded), to see convergence
metrics:
  converge_tolerance: 0.001
  settle_tolerance: 0.1
  steady_window: 10
