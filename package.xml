<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quad2d</name>
  <version>0.1.0</version>
  <description>Planar quadrotor looping: SQP trajectory optimization, MPC, simulator and disturbance nodes for ROS 2 Jazzy.</description>
  <maintainer email="quad2d@example.invalid">quad2d developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every requirement of setup.cfg (install_requires and the ros and test extras;
       tests/test_install.py checks it); keys ending in -pip install from PyPI, the ones
       rosdistro lacks are defined in rosdep/quad2d.yaml. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-qpsolvers-pip</exec_depend>
  <exec_depend>python3-osqp-pip</exec_depend>
  <exec_depend>python3-piqp-pip</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-yaml</test_depend>
  <test_depend>python3-mcap-pip</test_depend>
  <test_depend>python3-colcon-common-extensions</test_depend>
  <test_depend>python3-ruff-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
