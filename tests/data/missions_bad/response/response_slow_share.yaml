name: bad
vehicles: [1, 2, 3]
graph: {topology: ring, leader: all}
formation:
  type: static
  slots: [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
trajectory: {type: hover, point: [0, 0, 10]}
vehicle_response:
  z: {order: 2, gain: 1.02, tau: 0.17, delay: 0.08, slow_share: 1.2, tau_slow: 5.8}
