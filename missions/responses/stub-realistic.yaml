# The stub's `realistic` profile (sim_stub/config.py): a first-order velocity response, tau
# 0.35 s (yaw 0.15 s), accelerations limited to 4 m/s^2, and no dead time of its own: the 50 ms
# here is the uplink of missions/faults/radio.yaml (50 ms each way; TIMESYNC ages the poses for
# the downlink). Written from the profile, not identified; fly it with
#   swarm demo MISSION --profile realistic --faults missions/faults/radio.yaml \
#       --response missions/responses/stub-realistic.yaml
vehicle_response:
  velocity: odometry
  xy: {order: 1, gain: 1.0, tau: 0.35, delay: 0.05, acc_max: 4.0}
  z: {order: 1, gain: 1.0, tau: 0.35, delay: 0.05, acc_max: 4.0}
  yaw: {order: 1, gain: 1.0, tau: 0.15, delay: 0.05}
# The estimator from the profile's noise (docs/flying.md, "The realistic hexagon's error"): it
# measures the period's raw samples, position and velocity, and tracks the position, so the
# Net-MPC starts from the filter's estimate (the model written from the profile is exact here: the
# filter trusts it, velocity_std 0.02). Each mean carries the samples' noise over their count (3 cm/s
# for six velocity samples: 0.03 is conservative). The disturbance at half the chain's stability
# edge, horizontal and vertical alike: with the position tracked the in-process chain degrades from
# 0.3 m/s per sqrt(s) and goes unstable at 0.5 (vertically from 0.35). The yaw rate keeps the
# defaults' 0.1 and 0.1: with these numbers its heading wandered 0.1-0.15 rad.
estimator:
  measurement: position
  measurement_std: 0.03
  velocity_std: 0.02
  disturbance_std: 0.15
  yaw_measurement_std: 0.1
  yaw_disturbance_std: 0.1
