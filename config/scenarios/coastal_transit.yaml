# Held-out evaluation vessel (issue 23): nothing is tuned on it; `make eval` reports it beside
# harbour_patrol. A 15-minute coastal transit at 43 deg N: a fast crew boat (7 m/s) in a long swell,
# a 0.4 m/s tidal current across its track, the antenna on a 3 m arch 2 m aft and 0.5 m to port,
# a 1 Hz receiver (1.2 m white, 0.8 m correlated over 90 s). A 60 s outage across a 120 deg turn
# (`python bench/eval.py --scenario coastal_transit` reports its end), a 30 s outage on a straight leg.
name: coastal_transit
duration: 900.0
imu_rate: 100.0
start: {lat: 43.3, lon: 5.35, alt: 0.0, heading: 200.0, speed: 0.0}
pulses:
  - {start: 15.0, end: 40.0, surge_accel: 0.28, ramp: 4.0}      # 0 -> 7 m/s
  - {start: 100.0, end: 120.0, yaw_rate: 3.0, ramp: 3.0}
  - {start: 210.0, end: 240.0, yaw_rate: -4.0, ramp: 4.0}
  - {start: 300.0, end: 310.0, surge_accel: -0.1, ramp: 2.0}
  - {start: 380.0, end: 400.0, yaw_rate: 2.5, ramp: 3.0}
  - {start: 500.0, end: 530.0, yaw_rate: -4.0, ramp: 3.0}       # 120 deg turn inside the 60 s outage
  - {start: 620.0, end: 630.0, surge_accel: 0.1, ramp: 2.0}
  - {start: 760.0, end: 790.0, yaw_rate: 3.5, ramp: 3.0}
waves:
  - {period: 10.0, roll: 3.0, pitch: 2.0, heave: 0.8, phase: 0.9}
  - {period: 5.5, roll: 2.0, pitch: 1.0, heave: 0.2, phase: 2.2}
current: {east: 0.3, north: -0.27}
lever_arm: [-2.0, 0.5, 3.0]
imu: {grade: industrial, bias_instability: true}
gnss:
  rate_hz: 1.0
  sigma_h: 1.2
  sigma_v: 2.0
  correlated_sigma_h: 0.8
  correlated_sigma_v: 1.2
  correlation_time: 90.0
  outages: [[490.0, 550.0], [680.0, 710.0]]
  no_fix_probability: 0.0
initial_error: {position: 3.0, velocity: 0.05, heading: 0.5, levelling_time: 1.0}
