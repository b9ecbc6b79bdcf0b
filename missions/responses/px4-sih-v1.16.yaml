# PX4 v1.16.0 SITL, SIH quadrotor (airframe 10040): how its velocity answers offboard velocity
# setpoints, fitted on its recorded step responses (a setpoint/odometry CSV pair) by
#   swarm identify STEP_RESPONSES_DIR --axes xy z yaw --order auto --holdout 0.3 --velocity odometry
# Fly any mission with it: swarm fly MISSION --response missions/responses/px4-sih-v1.16.yaml
vehicle_response:
  velocity: odometry
  xy: {order: 2, gain: 1.0083, tau: 0.3217, delay: 0.1719, slow_share: 0.3738, tau_slow: 5.2557}   # held-out RMS 0.070 m/s, VAF 95.0 %
  z: {order: 1, gain: 0.9239, tau: 0.1741, delay: 0.0714}   # held-out RMS 0.060 m/s, VAF 96.0 %
  yaw: {order: 1, gain: 0.9281, tau: 0.2756, delay: 0.1327}   # held-out RMS 0.032 rad/s, VAF 96.1 %
# The estimator from the recordings' noise: PX4's ODOMETRY velocity is smooth (its second
# differences bound any white noise by 0.006-0.007 m/s per axis on the step responses; its reported
# velocity variance is its estimator's uncertainty, not a sample noise), and on those recordings
# this filter predicts the next 3 s as well with 0.01 as with 0.1 (14.7 cm; faster disturbances
# predict worse: 0.4 m/s per sqrt(s) 19.0 cm): `python benchmarks/px4_estimator_replay.py`. The
# disturbance keeps the default 0.1 m/s per sqrt(s) (a wind step's rejection).
# The yaw rate keeps the defaults' 0.1 and 0.1: told 0.01, the chain's headings wandered 0.15-0.28 rad.
estimator:
  measurement_std: 0.01
  yaw_measurement_std: 0.1
  yaw_disturbance_std: 0.1
