# Parameters for ../shared/data/husky_gps_imu (robot_localization's test1.bag): a Clearpath Husky
# with a MEMS IMU mounted rotated, a 2.5 Hz SBAS receiver publishing /fix with APPROXIMATED
# covariance, no /tf_static in the bag. Replay:
#   insgps replay ../shared/data/husky_gps_imu --out husky_out --params config/husky.yaml
/**:
  ros__parameters:
    imu_topic: /imu/data
    gnss_topic: /fix
    # Mounting found from the data: gravity reads on the IMU's +y axis at rest, the robot's forward
    # acceleration (wheel odometry) on its -z axis and its centripetal acceleration on -x, so the IMU
    # is rolled +90 deg and yawed -90 deg in base_link.
    imu.mounting_rpy: [90.0, 0.0, -90.0]
    # Noise from the driver's own covariances (0.098 m/s^2 and 0.02 rad/s per sample at 30 Hz:
    # vibration of a skid-steer robot, far above the chip's datasheet figures).
    imu.grade: consumer
    imu.accelerometer_noise_density: 0.018   # m/s^2/sqrt(Hz) = 0.098 / sqrt(30)
    imu.gyroscope_noise_density: 3.7e-3      # rad/s/sqrt(Hz) = 0.02 / sqrt(30)
    imu.gyroscope_bias_sigma: 1.0e-3         # rad/s: the gyros read ~4e-4 rad/s at the stops
    gnss.lever_arm: [0.0, 0.0, 0.0]          # not documented for this robot
    gnss.correlated_sigma_h: 0.5             # m: part of the stated error wanders for tens of s
    # The receiver's altitude wanders by 25 m within a minute (7 m -> -18 m in the first 80 s on
    # flat ground) against a stated 1.6-2 m: the vertical is worth little, and believed it tilts the
    # solution through the non-holonomic constraint below.
    gnss.correlated_sigma_v: 30.0
    gnss.correlation_time: 60.0
    # Heading: the driver's orientation has a yaw reference ~180 deg off the GNSS course (a
    # magnetometer convention), so align on the GNSS course instead; the robot drives ~1 m/s.
    init.use_imu_orientation: false
    init.min_speed: 0.5
    init.course_window: 15.0
    init.levelling_time: 2.0
    # A skid-steer robot does not slide sideways or leave the ground (non-holonomic constraint):
    # what bridges a GNSS outage (`make eval-real`). Valid at walking pace and on turns on the spot
    # too (the IMU sits within ~0.3 m of the turning centre: < 0.1 m/s of slip at 0.25 rad/s).
    constraints.nonholonomic: true
    constraints.lateral_sigma: 0.1
    constraints.vertical_sigma: 0.1
    constraints.min_speed: 0.05
