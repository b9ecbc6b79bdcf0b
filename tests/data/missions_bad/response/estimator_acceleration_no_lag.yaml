name: bad
vehicles: [1, 2, 3]
graph: {topology: ring, leader: all}
formation:
  type: static
  slots: [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
trajectory: {type: hover, point: [0, 0, 10]}
vehicle_response:
  xy: {order: 1, gain: 0.95, tau: 0.45, delay: 0.15}
  z: {order: 1, gain: 0.9, tau: 0.2, delay: 0.05}
  yaw: {order: 1, gain: 0.96, tau: 0.34, delay: 0.12}
  vehicles:
    2: {z: {order: 1, gain: 0.9, tau: 0, delay: 0.05}}
estimator: {kind: acceleration}
