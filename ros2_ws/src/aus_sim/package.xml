<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypelevel="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>aus_sim</name>
  <version>0.1.0</version>
  <description>Swarm model and simulator for online resilient recovery (MPGPD-RC): topology, meta-paths, attacks, recovery, resilience metrics, Gymnasium environment.</description>
  <maintainer email="dev@aus.local">AUS developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-networkx</exec_depend>
  <exec_depend>aus_msgs_py</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
