"""rclpy nodes: thin glue between ROS messages and mdp_planner.core."""
