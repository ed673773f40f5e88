<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>insgps_ros</name>
  <version>0.1.0</version>
  <description>Loosely coupled INS/GNSS integration in ECEF for marine vessels: strapdown INS node,
    15-state error-state EKF fusion node with closed-loop correction, sensor simulators and an
    offline MCAP bag runner.</description>
  <maintainer email="insgps_ros@example.com">insgps_ros developers</maintainer>
  <license>BSD-3-Clause</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <!-- /clock of insgps play -->
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- set_pose (geometry_msgs/PoseWithCovarianceStamped) is in geometry_msgs -->
  <!-- only with publish_tf: true (map -> odom -> base_link on /tf, tf2_msgs/TFMessage published
       with rclpy alone: tf2_ros is not needed) -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- The offline host (insgps simulate/replay/report/play/record) also needs rosbags and mcap,
       which have no rosdep key: after `rosdep install`, `pip install -r requirements.txt`
       (or `pip install rosbags mcap`). The live nodes do without them. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
