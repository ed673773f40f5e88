# Held-out evaluation run (issue 11): NOT used for tuning. A vessel in waves at 60 deg N for 20
# minutes, antenna on a 2.6 m mast, a good receiver (0.8 m white plus 0.6 m correlated over 120 s),
# a 60 s outage inside a 180 deg turn, a 30 s outage on a straight leg, 20 s of NO_FIX and a 25 m
# multipath jump. `python bench/eval.py --scenario sea_trial_60n` reports the error at the end of
# the 60 s outage (the first outage listed).
name: sea_trial_60n
duration: 1200.0
imu_rate: 100.0
start: {lat: 60.0, lon: 5.0, alt: 0.0, heading: 300.0, speed: 0.0}
pulses:
  - {start: 10.0, end: 30.0, surge_accel: 0.25, ramp: 3.0}      # 0 -> 5 m/s
  - {start: 120.0, end: 140.0, yaw_rate: -4.0, ramp: 3.0}
  - {start: 250.0, end: 280.0, yaw_rate: 5.0, ramp: 3.0}
  - {start: 330.0, end: 340.0, surge_accel: 0.15, ramp: 2.0}
  - {start: 420.0, end: 450.0, yaw_rate: -4.0, ramp: 3.0}
  - {start: 520.0, end: 530.0, sway_accel: 0.05, ramp: 3.0}
  - {start: 700.0, end: 736.0, yaw_rate: 5.0, ramp: 3.0}        # 180 deg turn inside the 60 s outage
  - {start: 820.0, end: 840.0, surge_accel: -0.15, ramp: 3.0}
  - {start: 960.0, end: 990.0, yaw_rate: -5.0, ramp: 3.0}
  - {start: 1100.0, end: 1120.0, yaw_rate: 4.0, ramp: 3.0}
waves:
  - {period: 6.5, roll: 5.0, pitch: 1.5, heave: 0.5, phase: 0.4}
  - {period: 9.0, roll: 2.0, pitch: 1.0, heave: 0.3, phase: 1.9}
  - {period: 4.2, roll: 1.0, pitch: 0.5, heave: 0.1, phase: 2.7}
lever_arm: [-0.5, 0.3, 2.6]      # antenna on a 2.6 m mast
imu: {grade: industrial, bias_instability: true}
gnss:
  rate_hz: 1.0
  sigma_h: 0.8
  sigma_v: 1.5
  correlated_sigma_h: 0.6
  correlated_sigma_v: 1.0
  correlation_time: 120.0
  outages: [[690.0, 750.0], [880.0, 910.0], [400.0, 420.0]]   # 60 s in the turn, 30 s, 20 s of NO_FIX
  no_fix_probability: 0.0
  jumps: [[1040.0, 1050.0, 20.0, 15.0, 0.0]]                   # 25 m multipath jump for 10 s
initial_error: {position: 3.0, velocity: 0.05, heading: 0.5, levelling_time: 1.0}
