# A survey launch on slow lines (issue 10): 0.3-1 m/s, long straight legs and U-turns, a consumer
# IMU, a 2 Hz receiver with 1 m white and 0.5 m correlated error, small waves, a 20 s outage on the
# slow leg. Slow platforms are where heading is least observable: at 0.3 m/s the accelerations of a
# turn (0.02 m/s^2) are below the consumer accelerometer's bias.
name: survey_slow
duration: 600.0
imu_rate: 50.0
start: {lat: 63.43, lon: 10.39, alt: 0.0, heading: 75.0, speed: 0.0}
pulses:
  - {start: 20.0, end: 30.0, surge_accel: 0.089, ramp: 1.0}     # 0 -> 0.8 m/s
  - {start: 150.0, end: 210.0, yaw_rate: 3.0, ramp: 3.0}        # U-turn to port
  - {start: 215.0, end: 225.0, surge_accel: -0.056, ramp: 1.0}  # slow line at 0.3 m/s
  - {start: 330.0, end: 390.0, yaw_rate: -3.0, ramp: 3.0}       # U-turn to starboard
  - {start: 395.0, end: 405.0, surge_accel: 0.078, ramp: 1.0}   # to 1.0 m/s
  - {start: 520.0, end: 550.0, yaw_rate: 3.0, ramp: 3.0}        # 90 deg to port
waves:
  - {period: 4.0, roll: 2.0, pitch: 1.0, heave: 0.1, phase: 0.0}
  - {period: 6.5, roll: 1.0, pitch: 0.5, heave: 0.1, phase: 1.0}
lever_arm: [0.0, 0.0, 1.5]       # antenna on a 1.5 m pole over the IMU
imu: {grade: consumer}
gnss:
  rate_hz: 2.0
  sigma_h: 1.0
  sigma_v: 2.0
  correlated_sigma_h: 0.5
  correlated_sigma_v: 1.0
  correlation_time: 60.0
  outages: [[260.0, 280.0]]
  no_fix_probability: 0.0
initial_error: {position: 1.0, velocity: 0.05, heading: 2.0, levelling_time: 5.0}  # m, m/s, deg, s
