# transfusion_msgs: the message types of transfusion-edge for ROS 2 (colcon build; see README.md here).
cmake_minimum_required(VERSION 3.8)
project(transfusion_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/SkeletonFrame.msg"
  "msg/Prediction.msg"
  "msg/PredictorStatus.msg"
  "msg/RejectedFrame.msg"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
