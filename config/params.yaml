# One parameter file for the whole stack (`/**/node_name: ros__parameters:`).
# A node ignores parameters it does not declare, so shared values live under /**.
# Node keys start with /**/ so that they apply under any namespace (-r __ns:=/robot1, the
# launch file's `namespace`): a bare `node_name:` key matches only the node at the root.
# rclpy applies the matching keys in the order they first appear, the later one winning.
/**:
  ros__parameters:
    robot_radius: 0.2        # [m] body (0.105 m) plus margin; every node inflates by this
    # Frames (REP 105: map -> odom -> base_link -> base_scan). odom drifts; the map pose
    # comes from TF map -> base_link where tf2_ros imports (a ROS 2 distro), else from
    # pose_topic moved on by odometry (pose_source: auto, tf or topic).
    frame_id: map
    odom_frame_id: odom
    base_frame_id: base_link
    pose_source: auto
    pose_topic: amcl_pose    # AMCL's topic; sim_node's localisation stand-in publishes it
    # The robot (TurtleBot3 Burger): sim_node simulates it, controller_node keeps to it.
    footprint_radius: 0.105  # [m] body; controller: a reading within it + 2 cm in the front
                             # half is a safety stop
    max_linear_speed: 0.22   # [m/s]
    max_angular_speed: 2.84  # [rad/s]
    max_linear_accel: 2.5    # [m/s^2]
    max_angular_accel: 3.2   # [rad/s^2] controller: turns on the spot slow down in time
    # Start pose [m, m, rad] (planner_node start, sim_node start_pose): by default the
    # embedded map's (package_paths.DEFAULT_START_POSE); set both for another map.

/**/map_node:
  ros__parameters:
    # map_source (file; or topic: the map from map_topic, from SLAM or map_server, and no
    # map published), map_topic (map), min_rebuild_period (5 s) are left out on purpose:
    # a key here outranks `-p map_source:=topic` on the command line.
    yaml_filename: ""        # empty: the embedded default map (config/maps/tb3_sandbox.yaml)
    keepout_filename: ""
    n_samples_by_area: true  # roadmap milestones: 200 x sqrt(free m^2), 300..20000 (sandbox ~740)
    n_samples: 2000          # milestones when n_samples_by_area is false

/**/planner_node:
  ros__parameters:
    algorithm: dijkstra      # dijkstra, astar (Euclidean heuristic) or bfs (fewest edges)
    graph: roadmap           # roadmap (PRM from map_node) or grid (8-connected, no corner cutting)
    smoothing: shortcut      # none, shortcut (greedy) or pso (shortcut, then PSO on the waypoints)
    allow_unknown: false     # unknown cells block plans (warehouse shelves are unknown)
    goal_tolerance: 0.25     # [m] a start/goal in an obstacle snaps to free space this close
    connect_k: 10            # roadmap nodes the start and the goal each join
    keepout_weight: 1.0      # graded keepout cell: each metre costs 1 + weight * value / 100
    pso_particles: 24
    pso_iterations: 60
    pso_radius: 0.5          # [m] how far PSO may move a waypoint
    pso_inertia: 0.7298      # Clerc-Kennedy constriction weights
    pso_c1: 1.49618
    pso_c2: 1.49618
    seed: 0
    planning_timeout: 5.0    # [s wall] compute_path_to_pose answers TIMEOUT after this long
    planner_ids: [GridBased] # compute_path_to_pose planner_id accepted besides "" (Nav2's BT id)

/**/decision_node:
  ros__parameters:
    solver: value_iteration  # value_iteration, policy_iteration or q_learning (Q-table on RouteEnv)
    gamma: 1.0               # 1.0: minimise the expected time to the goal
    tolerance: 1.0e-6        # [s] value iteration accuracy
    nominal_speed: 0.22      # [m/s] edge length -> travel time
    blocked_cost: 10.0       # [s] time lost when an edge turns out blocked (MDP failure cost)
    prior_model: constant    # constant (prior_success) or logistic (1 / (1 + exp(len - mean)))
    prior_success: 0.95      # prior probability that an edge is open
    prior_strength: 10.0     # prior weight in pseudo-observations
    belief_half_life: 3600.0 # [s] evidence decays half way back to the prior (a door stays shut)
    scan_evidence: 1.0       # blocked pseudo-observations per sighting of an edge blocked
    sighting_half_life: 30.0 # [s] a sighting's scans fade once no scan shows the blockage
    traverse_evidence: 1.0   # open pseudo-observations per traversal
    blocked_belief: 0.5      # below this an edge is reported as believed blocked
    scan_block_distance: 0.2   # [m] a scan return this close to an edge blocks it: the
                             # clearance edges keep from the map's walls (robot_radius)
    scan_min_hits: 3         # returns needed near an edge
    node_reached_distance: 0.3  # [m] the robot is at a roadmap node this close
    switch_margin: 0.1       # hysteresis: a new route must save more than 10 %
    max_evidence: 500.0      # cap on the evidence per edge beyond the prior (sets p_min)
    max_iterations: 100000   # value / policy iteration sweep limit
    resolve_belief_change: 0.02  # re-solve when an edge belief has moved this much
    q_learning_steps: 50000  # solver q_learning: env steps per re-solve, all robots together
    q_learning_envs: 256     # ... robots learning side by side (one numpy batch a step)
    q_learning_rate: 0.02    # a state-action's first step in a re-solve; its n-th a/(1+a(n-1))
    q_exploration_initial_eps: 0.3  # epsilon-greedy rate at the start of each re-solve ...
    q_exploration_final_eps: 0.05   # ... decaying linearly to this ...
    q_exploration_fraction: 0.5     # ... over this share of q_learning_steps
    seed: 0                  # Q-learning agent seed

/**/controller_node:
  ros__parameters:
    controller_type: td3     # learned (models/local_controller_td3.pt) or pure_pursuit (the
                             # classical fallback)
    model_path: ""           # empty: the shipped mdp_planner/models/local_controller_td3.pt
    lookahead: 0.6           # [m] point ahead on the route steered to (the model's training value)
    goal_tolerance: 0.15     # [m] stop this close to the route's last point
    safety_distance: 0.2     # [m] a scan reading this close ahead stops forward motion
    rotate_to_heading_angle: 0.4  # [rad] pure pursuit turns on the spot above this bearing
    recovery_lookahead: 0.25 # [m] after a safety stop: back off, then track the path closely
    recovery_distance: 1.0   # [m] ... for this much of the path
    control_rate: 10.0       # [Hz] cmd_vel rate (node clock: sim time with use_sim_time)
    odom_timeout: 0.5        # [s] stop when odometry goes silent
    scan_timeout: 1.0        # [s] forward motion stops when scans go silent (every controller)

/**/navigator_node:
  ros__parameters:
    goal_tolerance: 0.25     # [m] succeeded: at rest this close to the plan's end
    stopped_speed: 0.02      # [m/s, rad/s] at rest below both
    progress_timeout: 30.0   # [s] abort when the robot has not moved progress_radius this long
    progress_radius: 0.5     # [m] (Nav2 SimpleProgressChecker: 0.5 m in 10 s)
    plan_match_distance: 0.5 # [m] a plan ending further from the goal is not its answer
    reason_wait: 1.0         # [s] wait for the planner's logged reason after an empty plan
    stop_timeout: 5.0        # [s] after a cancel, the longest wait for rest (route stopped)
    nominal_speed: 0.22      # [m/s] ETA speed while the robot stands
    speed_window: 5.0        # [s] ETA: mean speed over this
    abort_on_collision: true # a new sim contact aborts the goal (blocked)
    feedback_rate: 5.0       # [Hz wall]
    planner_node_name: planner_node

/**/sim_node:
  ros__parameters:
    yaml_filename: ""        # empty: the world is map_node's "map" topic
    allow_unknown: false     # unknown cells are walls (warehouse shelves are unknown)
    real_time_factor: 0.0    # 0 = as fast as possible ...
    max_real_time_factor: 3.0  # ... but at most 3x wall time, so the stack keeps up on 2 cores
    physics_rate: 100.0      # [Hz sim]
    odom_rate: 20.0          # [Hz sim] every node reads odometry: 50 Hz cost twice the CPU
    scan_rate: 10.0          # [Hz sim]
    clock_rate: 10.0         # [Hz sim] every use_sim_time node handles each clock message
                             # (~1 ms of rclpy each); 10 Hz ticks the 10 Hz controller, as
                             # gazebo_ros_init's default publish_rate does
    cmd_timeout: 0.5         # [s sim] no cmd_vel for this long: the robot stops
    max_command_age: 0.25    # [s sim] a moving robot waits for a cmd_vel this fresh (lockstep
                             # with the 10 Hz controller however busy the machine is)
    engine: bullet           # bullet (pybullet rayTestBatch) or planar (exact numpy geometry,
                             # ~2-10x faster: for training)
    blocker_size: 0.3        # [m] side of the boxes on the blockers topic
    scan_noise_std: 0.0      # [m]
    odom_drift_linear: 0.02  # odometry scale error: 2 % of the distance driven ...
    odom_drift_angular: 0.02 # ... and 0.02 rad per rad turned (signs from seed)
    localization: true       # stand in for AMCL: amcl_pose and map -> odom from ground truth
    pose_rate: 5.0           # [Hz sim] amcl_pose and map -> odom
    transform_tolerance: 0.5 # [s] map -> odom post-dated, as AMCL's (TF lookups at "latest")
    seed: 0
