"""Pure algorithms (numpy/scipy/torch). Nothing here imports rclpy or a message type."""
