<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cdp_env_node</name>
  <version>0.1.0</version>
  <description>MuJoCo simulation node: runs N environments with the newest policy and publishes finished episodes.</description>
  <maintainer email="cdp-team@example.com">CDP team</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>cdp_msgs</exec_depend>
  <exec_depend>cdp_core</exec_depend>
  <exec_depend>cdp_bridge</exec_depend>
  <exec_depend>std_srvs</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
