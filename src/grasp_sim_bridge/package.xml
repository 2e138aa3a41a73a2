<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>grasp_sim_bridge</name>
  <version>0.1.0</version>
  <description>A headless pybullet world with an eye-in-hand Franka Panda, the ROS 2 bridge node that publishes its camera and runs its arm, and the grasp-trial runner.</description>
  <maintainer email="maintainers@aegdn-ros.invalid">AE-GDN ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>aegdn_core</exec_depend>
  <exec_depend>aegdn_interfaces</exec_depend>
  <exec_depend>aegdn_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-pybullet</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-trimesh</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
