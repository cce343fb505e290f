"""The whole rig on a native ROS 2 install: drive, interrogator and shape.

    ros2 launch ctsdr rig.launch.py                      # lab: /dev/ttyUSB0 and the ODiSI PC
    ros2 launch ctsdr rig.launch.py sim:=true            # sim_stage and mock_odisi instead
    ros2 launch ctsdr rig.launch.py port:=/dev/ttyACM0 odisi_host:=192.168.1.20

The venv has no `launch`; there `ctsdr demo` brings the same nodes up
(`ctsdr_tools.bringup`).
"""
from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration


def generate_launch_description() -> LaunchDescription:
    launch_dir = os.path.join(get_package_share_directory('ctsdr'), 'launch')

    def include(name: str, arguments: dict[str, object]) -> IncludeLaunchDescription:
        return IncludeLaunchDescription(
            PythonLaunchDescriptionSource(os.path.join(launch_dir, name)),
            launch_arguments=list(arguments.items()))

    sim = LaunchConfiguration('sim')
    return LaunchDescription([
        DeclareLaunchArgument('sim', default_value='false',
                              description='simulated Arduino and mock ODiSI instead of hardware'),
        DeclareLaunchArgument('port', default_value='/dev/ttyUSB0',
                              description='serial port of the drive Nano'),
        DeclareLaunchArgument('odisi_host', default_value='127.0.0.1',
                              description='ODiSI control PC address'),
        include('drive.launch.py', {'sim': sim, 'port': LaunchConfiguration('port')}),
        include('interrogator.launch.py', {'use_mock': sim,
                                           'host': LaunchConfiguration('odisi_host')}),
        include('shape.launch.py', {}),
    ])
