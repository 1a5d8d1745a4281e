"""QoS profiles shared by every node (DESIGN.md, topic table)."""

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

#: map, keepout_mask, roadmap, plan: a late subscriber still gets the last message.
LATCHED = QoSProfile(
    depth=1,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: goal_pose, route, cmd_vel, odom and the other plain streams.
RELIABLE = QoSProfile(
    depth=10,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: odom where it is polled (nodes/polled.py): it queues while the node does other
#: things, and a map-frame fix is matched against the odometry around its stamp. 2 s at
#: 20 Hz: an older fix is used as it is; each queued message costs ~0.4 ms to take.
ODOM_QUEUE = QoSProfile(
    depth=40,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: scan: best effort, as sensor drivers publish it.
SENSOR = qos_profile_sensor_data
