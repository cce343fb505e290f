"""Drive: drive_node on the real stage, or on sim_stage with sim:=true (native ROS 2 install).

    ros2 launch ctsdr drive.launch.py                 # /dev/ttyUSB0 from config/drive_node.yaml
    ros2 launch ctsdr drive.launch.py sim:=true       # starts sim_stage on /tmp/ctsdr-stage
    ros2 launch ctsdr drive.launch.py port:=/dev/ttyACM0
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

SIM_LINK = '/tmp/ctsdr-stage'


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory('ctsdr')
    params = os.path.join(share, 'config', 'drive_node.yaml')
    sim = LaunchConfiguration('sim')
    port = LaunchConfiguration('port')
    return LaunchDescription([
        DeclareLaunchArgument('sim', default_value='false', description='run sim_stage and use it'),
        DeclareLaunchArgument('port', default_value='/dev/ttyUSB0', description='serial port of the Nano'),
        ExecuteProcess(
            cmd=[os.path.join(share, '..', '..', 'lib', 'ctsdr', 'sim_stage'),
                 '--config', os.path.join(share, 'config', 'sim_stage.yaml'), '--link', SIM_LINK],
            condition=IfCondition(sim), output='screen'),
        Node(package='ctsdr', executable='drive_node', name='drive_node', output='screen',
             parameters=[params, {'port': PythonExpression(
                 ["'", SIM_LINK, "' if '", sim, "' == 'true' else '", port, "'"])}]),
    ])
