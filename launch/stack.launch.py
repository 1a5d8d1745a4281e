"""Launch the whole mdp_planner stack: `ros2 launch mdp_planner stack.launch.py`.

Same nodes and parameter file as the ``stack`` executable. Arguments: ``namespace`` (every
node in it, e.g. ``namespace:=robot1``; sim time stays on the global ``/clock``),
``use_sim_time``, ``use_sim`` (start sim_node; false when a robot or another simulator
provides ``odom``, ``scan`` and ``/clock``), ``params_file`` and ``map``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description():
    """Map, planner, decision, controller and (with use_sim) sim nodes from params_file."""
    share = get_package_share_directory('mdp_planner')
    namespace = LaunchConfiguration('namespace')
    params = LaunchConfiguration('params_file')
    map_yaml = LaunchConfiguration('map')
    args = [
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of every node (empty: the root)'),
        DeclareLaunchArgument('use_sim_time', default_value='true',
                              description='follow /clock (from sim_node, or a simulator)'),
        DeclareLaunchArgument('use_sim', default_value='true',
                              description='start sim_node, the simulated robot'),
        DeclareLaunchArgument('params_file',
                              default_value=os.path.join(share, 'config', 'params.yaml'),
                              description='ROS parameter file for every node'),
        DeclareLaunchArgument('map',
                              default_value=os.path.join(share, 'config', 'maps',
                                                         'tb3_sandbox.yaml'),
                              description='Nav2 map_server YAML'),
    ]
    # launch_ros keys a dict by the node's full name, so these win over params_file.
    sim_time = {'use_sim_time': ParameterValue(LaunchConfiguration('use_sim_time'),
                                               value_type=bool)}
    nodes = [
        # sim_node is the clock: it never runs on sim time itself.
        Node(package='mdp_planner', executable='sim_node', name='sim_node',
             namespace=namespace, output='screen', condition=IfCondition(
                 LaunchConfiguration('use_sim')),
             parameters=[params, {'yaml_filename': map_yaml, 'use_sim_time': False}]),
        Node(package='mdp_planner', executable='map_node', name='map_node',
             namespace=namespace, output='screen',
             parameters=[params, sim_time, {'yaml_filename': map_yaml}]),
        Node(package='mdp_planner', executable='planner_node', name='planner_node',
             namespace=namespace, output='screen', parameters=[params, sim_time]),
        Node(package='mdp_planner', executable='decision_node', name='decision_node',
             namespace=namespace, output='screen', parameters=[params, sim_time]),
        Node(package='mdp_planner', executable='controller_node', name='controller_node',
             namespace=namespace, output='screen', parameters=[params, sim_time]),
        Node(package='mdp_planner', executable='navigator_node', name='navigator_node',
             namespace=namespace, output='screen', parameters=[params, sim_time]),
    ]
    return LaunchDescription(args + nodes)
