name: bad
origin: {lat: 47.397742, lon: 8.545594, alt: 488.0}
vehicles: [1, 2]
graph: {topology: chain, leader: all}
formation:
  type: static
  slots: [[0, 0, 0], [2, 0, 0]]
trajectory:
  type: route
  speed: 2.0
  waypoints:
    - {lat: 47.397742, lon: 8.545594, rel_alt: 5.0}
    - {speed: 3.0, loiter: 2.0}
