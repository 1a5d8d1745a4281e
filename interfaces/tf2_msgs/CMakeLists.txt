# Subset of tf2_msgs (geometry2, branch jazzy, 0.36.4): only msg/TFMessage, the type of /tf
# and /tf_static. Upstream's file also generates TF2Error, FrameGraph and LookupTransform,
# which mdp_planner does not use and which would multiply the build time.
cmake_minimum_required(VERSION 3.5)
project(tf2_msgs)

# Default to C++17
if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
  set(CMAKE_CXX_STANDARD_REQUIRED ON)
endif()

find_package(ament_cmake)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES builtin_interfaces geometry_msgs
)

ament_package()
