"""Interrogator bring-up: odisi_node, optionally against mock_odisi.

    ros2 launch ctsdr interrogator.launch.py                # mock + client
    ros2 launch ctsdr interrogator.launch.py use_mock:=false host:=192.168.1.20
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory('ctsdr'), 'config')
    use_mock = LaunchConfiguration('use_mock')
    host = LaunchConfiguration('host')
    return LaunchDescription([
        DeclareLaunchArgument('use_mock', default_value='true',
                              description='start mock_odisi on 127.0.0.1'),
        DeclareLaunchArgument('host', default_value='127.0.0.1',
                              description='ODiSI control PC address'),
        Node(package='ctsdr', executable='mock_odisi', name='mock_odisi',
             parameters=[os.path.join(config, 'mock_odisi.yaml')],
             condition=IfCondition(use_mock), output='screen'),
        Node(package='ctsdr', executable='odisi_node', name='odisi_node',
             parameters=[os.path.join(config, 'odisi_node.yaml'), {'host': host}],
             output='screen'),
    ])
