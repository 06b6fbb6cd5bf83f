<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cdp_policy_node</name>
  <version>0.1.0</version>
  <description>Serves an exported CDP policy on a robot: a lifecycle node with rclpy, numpy and onnxruntime only (no torch, no gymnasium).</description>
  <maintainer email="cdp-team@example.com">CDP team</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>cdp_msgs</exec_depend>
  <exec_depend>cdp_core</exec_depend>
  <exec_depend>cdp_bridge</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
