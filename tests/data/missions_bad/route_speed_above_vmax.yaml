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
    - [0.0, 0.0, 5.0]
    - {lat: 47.397922, lon: 8.545594, rel_alt: 5.0, speed: 6.0}
limits: {v_max: [5.0, 5.0, 3.0]}
