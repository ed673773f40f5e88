# insgps_ros parameters (ROS 2 parameter file): the same file for the live nodes
#   ros2 run insgps_ros fusion_node --ros-args --params-file config/insgps_ros.yaml
# and offline
#   insgps replay BAG --out OUT --params config/insgps_ros.yaml
# Keys may be dotted (imu.grade) or nested (imu: {grade: ...}). Unknown keys are an error.
# Everything is under /** on purpose: rcl applies a node's own section (fusion_node:) after /**
# and after -p, so a key in a node section cannot be overridden with -p NAME:=VALUE.
# Every node takes the keys it declares and checks the others it is given.
/**:
  ros__parameters:
    imu_topic: /imu/data
    gnss_topic: /gps/fix
    gnss.lever_arm: [0.0, 0.0, 0.0]        # m, IMU origin -> antenna, body FLU
    imu.grade: industrial                  # preset: consumer | industrial | tactical | navigation
    imu.gyroscope_noise_density: 4.4e-5    # rad/s/sqrt(Hz)       (Kalibr imu.yaml names and units)
    imu.gyroscope_random_walk: 5.9e-7      # rad/s^2/sqrt(Hz)
    imu.accelerometer_noise_density: 1.0e-3  # m/s^2/sqrt(Hz)
    imu.accelerometer_random_walk: 4.8e-5    # m/s^3/sqrt(Hz)
    imu.gyroscope_bias_sigma: 2.4e-5       # rad/s, initial (turn-on) bias 1-sigma
    imu.accelerometer_bias_sigma: 9.8e-3   # m/s^2
    imu.gyroscope_bias_instability: 4.85e-6      # rad/s (1 deg/h), Gauss-Markov in-run bias 1-sigma
    imu.gyroscope_bias_correlation_time: 300.0   # s; 0: random walk only
    imu.accelerometer_bias_instability: 2.94e-4  # m/s^2 (0.03 mg)
    imu.accelerometer_bias_correlation_time: 300.0
    filter.scale_factors: true             # 21 states where imu.grade says (consumer) or imu.*_scale_sigma is set
    datum: []                              # [lat_deg, lon_deg, alt_m]; empty: the first valid fix
    initial_heading: .nan                  # deg clockwise from North; set it for your vessel
    ins.mode: external                     # external: with ins_node; internal: fusion_node alone
    publish_tf: false                      # true: map -> odom -> base_link on /tf
    output.rate: 0.0                       # Hz of /odometry/filtered, /gps/filtered, /tf; 0: every IMU sample
