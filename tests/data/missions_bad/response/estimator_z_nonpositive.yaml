name: bad
vehicles: [1, 2, 3]
graph: {topology: ring, leader: all}
formation:
  type: static
  slots: [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
trajectory: {type: hover, point: [0, 0, 10]}
estimator: {z_disturbance_std: -0.5}
