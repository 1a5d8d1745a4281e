<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mdp_planner</name>
  <version>0.1.0</version>
  <description>
    PRM global planner with Dijkstra/A*, an MDP and Q-learning decision layer for
    possibly blocked corridors, a TD3 local controller and a headless pybullet
    simulation of a TurtleBot3-like robot.
  </description>
  <maintainer email="dev@mdp-planner.invalid">mdp_planner developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>nav2_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/stack.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Pillow: PNG maps (core/occupancy.py) -->
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-pybullet-pip</exec_depend>
  <!-- edt (core/occupancy.distance_to_true, optional: scipy's EDT without it) has no
       rosdep key either: pip install edt==3.1.2. -->
  <!-- torch (TD3 controller, core/td3.py) and gymnasium (sim/nav_env.py, core/route_mdp.py)
       have no rosdep key in ros/rosdistro's rosdep/python.yaml (python3-pytorch-pip is
       end-of-life there); install them with pip from requirements.txt
       (torch==2.13.0 CPU build, gymnasium==1.4.0), e.g. `pip install -r requirements.txt`,
       or pass skip-keys to rosdep. -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-networkx</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
