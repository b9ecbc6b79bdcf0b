# A geodetic route for the virtual leader: four vehicles in a 2 m square fly a 20 m north, 20 m
# east, 20 m south route near PX4 SITL's default home, each leg at its own speed, loitering 4 s
# at the north-east corner, headed along the track. Fly it with: swarm demo missions/route.yaml
name: route
description: four vehicles in a 2 m square fly a 3-leg geodetic route (north, east, south) at 5-8 m
origin: {lat: 47.397742, lon: 8.545594, alt: 488.0}   # the world ENU frame (AMSL alt)
vehicles: [1, 2, 3, 4]
graph:
  topology: ring
  leader: all
formation:
  type: static
  slots: [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]]
  yaw: 0.0                       # added to the route's heading
trajectory:
  type: route
  speed: 2.0                     # m/s, every leg without its own
  acceleration: 1.0              # m/s^2 (the default): the corner blend is sized so |a| <= 1
  start_time: 3.0                # s of hover at the first waypoint before the route starts
  yaw: {mode: track}             # face along each leg, turning in place during the loiter
  waypoints:
    - {lat: 47.397742, lon: 8.545594, rel_alt: 5.0}              # above the origin
    - {lat: 47.397922, lon: 8.545594, rel_alt: 5.0}              # 20 m north
    - {lat: 47.397922, lon: 8.545860, rel_alt: 8.0, speed: 3.0, loiter: 4.0}   # 20 m east, climbing 3 m
    - {lat: 47.397742, lon: 8.545860, alt: 494.0}                # 20 m south, 6 m above the origin
controller: {horizon: 15, ts: 0.2, q: 2.0, r: 0.1, backend: qp}
limits:
  v_max: [4.0, 4.0, 2.0]
  yaw_rate_max: 1.0
  d_max: 50.0
  d_min: 0.8
  z_min: 0.0
  geofence: {min: [-15.0, -15.0, -0.5], max: [40.0, 40.0, 20.0]}
flight:
  takeoff_altitude: 5.0
  phases:
    - {name: route, duration: 45.0}
  end: land
simulation:
  duration: 45.0
  initial: ground_random
  area: [[-4.0, -4.0], [4.0, 4.0]]
  min_separation: 1.5
  seed: 3
