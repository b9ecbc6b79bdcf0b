# PX4 v1.16.0 SITL, SIH quadrotor (airframe 10040): how its velocity answers offboard velocity
# setpoints, fitted on its recorded step responses (a setpoint/odometry CSV pair) by
#   swarm identify STEP_RESPONSES_DIR --axes xy z yaw --order auto --holdout 0.3 --velocity odometry
# xy's acc_max (PX4's tilt limit, the estimator's saturation guard) is the median of the six
# vehicles' fits of the recorded hexagon flight (3.19-4.47 m/s^2):
#   swarm identify HEXAGON_FLIGHT/flight.tlog.gz --axes xy --velocity odometry --acc-limit
# Fly any mission with it: swarm fly MISSION --response missions/responses/px4-sih-v1.16.yaml
vehicle_response:
  velocity: odometry
  xy: {order: 2, gain: 1.0083, tau: 0.3217, delay: 0.1719, slow_share: 0.3738, tau_slow: 5.2557, acc_max: 4.04}   # held-out RMS 0.070 m/s, VAF 95.0 %
  z: {order: 1, gain: 0.9239, tau: 0.1741, delay: 0.0714}   # held-out RMS 0.060 m/s, VAF 96.0 %
  yaw: {order: 1, gain: 0.9281, tau: 0.2756, delay: 0.1327}   # held-out RMS 0.032 rad/s, VAF 96.1 %
# The estimator whose prediction of PX4's position over the Net-MPC's 3 s is closest on both
# recordings (python benchmarks/px4_estimator_replay.py --measurement-std 0.03 0.1
# --disturbance-std 0.05 0.1 0.2 0.4; docs/identify.md): the period's mean velocity, the
# position's increment (PX4's position wanders from its ODOMETRY velocity's integral), and a
# disturbance of 0.2 m/s per sqrt(s). The yaw rate keeps 0.1 and 0.1 (the replay scores x and y).
estimator:
  measurement: period_mean
  measurement_std: 0.1
  disturbance_std: 0.2
  yaw_measurement_std: 0.1
  yaw_disturbance_std: 0.1
