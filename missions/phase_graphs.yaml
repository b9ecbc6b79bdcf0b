# A phase's own graph, limits and trajectory: four vehicles hold a square on the complete graph,
# then the second phase switches the Net-MPC to a leader-follower chain (only vehicle 1 pinned),
# widens d_min, lowers v_max, changes to a line abreast and sets off east along a route on the
# phase's own clock, blended in from the hover (docs/missions.md, "Graphs, limits and
# trajectories per phase"). Every structure is built before arming. Fly it:
# swarm demo missions/phase_graphs.yaml
name: phase_graphs
description: four vehicles change graph, limits, formation and trajectory between two phases
vehicles: [1, 2, 3, 4]
graph: {topology: complete, leader: all}
formation:
  type: static
  slots: [[-1.25, -1.25, 0.0], [1.25, -1.25, 0.0], [1.25, 1.25, 0.0], [-1.25, 1.25, 0.0]]
trajectory: {type: hover, point: [0.0, 0.0, 5.0]}
controller: {horizon: 15, ts: 0.2, q: 2.0, r: 0.1, backend: qp}
limits:
  v_max: [2.0, 2.0, 1.5]
  yaw_rate_max: 1.0
  d_max: 30.0
  d_min: 1.0
  z_min: 0.0
  geofence: {min: [-15.0, -15.0, -0.5], max: [15.0, 15.0, 12.0]}
flight:
  takeoff_altitude: 5.0
  phases:
    - {name: square, duration: 6.0}
    - name: chain
      duration: 14.0
      graph: {topology: chain, leader: [1]}            # leader-follower: 2, 3, 4 follow through the chain
      limits: {d_min: 1.5, v_max: [1.5, 1.5, 1.0]}     # the others stay in force
      formation: {type: line, spacing: 2.5, heading: 0.0}
      trajectory:                                       # on the phase's clock: t = 0 at its start
        type: route
        speed: 1.0
        start_time: 3.0
        waypoints: [[0.0, 0.0, 5.0], [6.0, 0.0, 5.0]]
      transition: {duration: 5.0}
  end: land
simulation:
  duration: 20.0
  initial: slots
  perturbation: 0.3
  seed: 3
