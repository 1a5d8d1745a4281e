"""The robot the stack is tuned for: a TurtleBot3 Burger (Nav2's tb3 parameters).

One definition of its body and limits: the simulator's RobotConfig, the controller's
ControlSettings, the observation's scales and the planners' nominal speed default to these.
"""

BODY_RADIUS = 0.105        # [m] footprint radius
MAX_LINEAR_SPEED = 0.22    # [m/s] forward speed limit, also the planners' nominal speed
MAX_ANGULAR_SPEED = 2.84   # [rad/s]
MAX_LINEAR_ACCEL = 2.5     # [m/s^2]
MAX_ANGULAR_ACCEL = 3.2    # [rad/s^2]
