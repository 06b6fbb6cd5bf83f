<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cdp_core</name>
  <version>0.1.0</version>
  <description>ROS-free core of the CDP stack: replay buffer, HER sampler, rewards, density model, priorities, DDPG, normalizers, policy packing.</description>
  <maintainer email="cdp-team@example.com">CDP team</maintainer>
  <license>MIT</license>

  <exec_depend>python3-numpy</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
