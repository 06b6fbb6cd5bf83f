<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cdp_tools</name>
  <version>0.1.0</version>
  <description>Command-line tools of the CDP stack: a `ros2` command (run, topic, service, param, node, interface) with ros2cli's syntax for machines without ros2cli, the run script's config reader (run_params) and learning-curve plots.</description>
  <maintainer email="cdp-team@example.com">CDP team</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>cdp_core</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
