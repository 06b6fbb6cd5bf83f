cmake_minimum_required(VERSION 3.8)
project(cdp_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Episode.msg"
  "msg/PolicyParams.msg"
  "msg/TestResult.msg"
  "msg/EpochStats.msg"
  "msg/ReplayStats.msg"
  "msg/DensityStats.msg"
  "msg/TaskSpec.msg"
  "srv/SampleBatch.srv"
  "srv/RefitDensity.srv"
  "srv/UpdatePriorities.srv"
  "srv/CurrentPolicy.srv"
  "msg/GoalObservation.msg"
  "msg/PolicyCommand.msg"
  "action/ReachGoal.action"
  DEPENDENCIES builtin_interfaces action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
