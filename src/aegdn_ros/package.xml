<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>aegdn_ros</name>
  <version>0.1.0</version>
  <description>ROS 2 nodes of the AE-GDN suite: the grasp detector (RGB-D in, grasp poses out), the grasp executor and bag replay.</description>
  <maintainer email="maintainers@aegdn-ros.invalid">AE-GDN ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>aegdn_core</exec_depend>
  <exec_depend>aegdn_interfaces</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <!-- launch/detector.launch.py, for full ROS 2 installs (not available from the package registry) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-scipy</test_depend>
  <test_depend>python3-yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
