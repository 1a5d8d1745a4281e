"""pybullet simulation of the robot and a gymnasium environment. No rclpy here."""
