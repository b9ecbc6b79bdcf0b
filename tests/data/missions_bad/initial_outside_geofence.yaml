name: bad
vehicles: [{id: 1, initial: [0, 0, 0]}, {id: 2, initial: [2, 0, 0]}, {id: 3, initial: [99, 0, 0]}]
graph: {topology: ring, leader: all}
formation:
  type: static
  slots: [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
trajectory: {type: hover, point: [0, 0, 10]}
limits: {geofence: {min: [-10, -10, -1], max: [10, 10, 30]}}
