name: bad
vehicles: [1, 2, 3]
graph: {topology: ring, leader: all}
formation:
  type: static
  slots: [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
trajectory: {type: hover, point: [0, 0, 10]}
limits: {geofence: {min: [-1, -10, 0], max: [1, 10, 30]}}
