<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypelevel="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>aus_policy</name>
  <version>0.1.0</version>
  <description>Recovery policies for autonomous unmanned swarms (heuristic baselines, GA planner, learned teacher/student) and the evaluation command.</description>
  <maintainer email="dev@aus.local">AUS developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>aus_sim</exec_depend>
  <exec_depend>aus_msgs_py</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
