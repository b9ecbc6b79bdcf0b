# PX4 v1.16.0 SITL, SIH quadrotor (airframe 10040): how its velocity answers offboard velocity
# setpoints, fitted on its recorded step responses (a setpoint/odometry CSV pair) by
#   swarm identify STEP_RESPONSES_DIR --axes xy z yaw --order auto --holdout 0.3 --velocity odometry
# Fly any mission with it: swarm fly MISSION --response missions/responses/px4-sih-v1.16.yaml
vehicle_response:
  velocity: odometry
  xy: {order: 2, gain: 1.0083, tau: 0.3217, delay: 0.1719, slow_share: 0.3738, tau_slow: 5.2557}   # held-out RMS 0.070 m/s, VAF 95.0 %
  z: {order: 1, gain: 0.9239, tau: 0.1741, delay: 0.0714}   # held-out RMS 0.060 m/s, VAF 96.0 %
  yaw: {order: 1, gain: 0.9281, tau: 0.2756, delay: 0.1327}   # held-out RMS 0.032 rad/s, VAF 96.1 %
