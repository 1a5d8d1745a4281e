"""Launch the whole mdp_planner stack: `ros2 launch mdp_planner stack.launch.py`.

Same nodes and parameter file as the ``stack`` executable; every node but sim_node runs on
sim time from sim_node's ``clock``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Map, planner, decision, controller and sim nodes from config/params.yaml."""
    share = get_package_share_directory('mdp_planner')
    params = LaunchConfiguration('params_file')
    map_yaml = LaunchConfiguration('map')
    args = [
        DeclareLaunchArgument('params_file',
                              default_value=os.path.join(share, 'config', 'params.yaml'),
                              description='ROS parameter file for every node'),
        DeclareLaunchArgument('map',
                              default_value=os.path.join(share, 'config', 'maps',
                                                         'tb3_sandbox.yaml'),
                              description='Nav2 map_server YAML'),
    ]
    sim_time = {'use_sim_time': True}
    nodes = [
        Node(package='mdp_planner', executable='sim_node', name='sim_node', output='screen',
             parameters=[params, {'yaml_filename': map_yaml}]),
        Node(package='mdp_planner', executable='map_node', name='map_node', output='screen',
             parameters=[params, sim_time, {'yaml_filename': map_yaml}]),
        Node(package='mdp_planner', executable='planner_node', name='planner_node',
             output='screen', parameters=[params, sim_time]),
        Node(package='mdp_planner', executable='decision_node', name='decision_node',
             output='screen', parameters=[params, sim_time]),
        Node(package='mdp_planner', executable='controller_node', name='controller_node',
             output='screen', parameters=[params, sim_time]),
    ]
    return LaunchDescription(args + nodes)
