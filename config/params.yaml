# One parameter file for the whole stack (`node_name: ros__parameters:`).
# A node ignores parameters it does not declare, so shared values live under /**.
/**:
  ros__parameters:
    robot_radius: 0.2        # [m] body (0.105 m) plus margin; every node inflates by this
    frame_id: map

map_node:
  ros__parameters:
    yaml_filename: ""        # empty: the embedded default map (config/maps/tb3_sandbox.yaml)
    keepout_filename: ""

planner_node:
  ros__parameters: {}

decision_node:
  ros__parameters: {}

controller_node:
  ros__parameters: {}

sim_node:
  ros__parameters: {}
