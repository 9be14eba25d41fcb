<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>agonist_ros</name>
  <version>0.1.0</version>
  <description>
    Real-time joint-angle control of pneumatic musculoskeletal robots (a 1-DOF joint and a
    17-DOF five-fingered hand) by antagonistic muscle ratio (Ar) and activity (Ac): Ar/Ac + PID
    controller, CAN-bus valve driver, joint-angle sensor bridge and a musculoskeletal simulator.
  </description>
  <maintainer email="agonist-ros@example.org">agonist_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <!-- canopen, cantools and rosbags have no Ubuntu package and no rosdep key that installs
       them: requirements-lab.txt lists them for pip (README, "On the lab PC") -->
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
