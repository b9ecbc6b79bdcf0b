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
# The estimator from the profile's noise (docs/flying.md, "The realistic chain's error"): the
# period's mean velocity (every 30 Hz sample, not the latest alone), whose noise is the velocity
# samples' 3 cm/s or less, and a disturbance fast enough for the gusts (0.15 m/s per sqrt(s): the
# chain's in-process loop goes unstable between 0.3 and 0.4, so half of the edge and less). The
# yaw rate keeps the defaults' 0.1 and 0.1: with these numbers its heading wandered 0.1-0.15 rad.
# The up column's disturbance by the same rule on its own edge: the chain's vertical loop goes
# unstable between 0.7 and 1.0 (no mean wind and no moving reference there), so 0.35
# (docs/flying.md, "The realistic hexagon's vertical error").
estimator:
  measurement: period_mean
  measurement_std: 0.03
  disturbance_std: 0.15
  z_disturbance_std: 0.35
  yaw_measurement_std: 0.1
  yaw_disturbance_std: 0.1
