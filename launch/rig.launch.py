"""The whole rig on a native ROS 2 install: the profiles of `ctsdr bringup`, same YAML files.

    ros2 launch ctsdr rig.launch.py profile:=lab                 # /dev/ttyUSB0 and the ODiSI PC
    ros2 launch ctsdr rig.launch.py profile:=lab port:=/dev/ttyACM0 odisi_host:=192.168.1.20
    ros2 launch ctsdr rig.launch.py profile:=sim rviz:=true      # sim_stage, mock_odisi, sim_arm

Profiles (ctsdr_tools.bringup.profile_nodes lists the same nodes; test/test_tools_launch.py
checks that they agree): lab = bag_recorder, supervisor, odisi_node, shape_node,
shape_world, drive_node; sim adds sim_stage (pty linked at /tmp/ctsdr-stage), mock_odisi
(port 50000 of config/mock_odisi.yaml) and sim_arm. Every node reads config/<name>.yaml.
`sim:=true` is the older spelling of profile:=sim. The venv has no `launch`; there
`ctsdr bringup sim|lab` starts the same profiles (it adds restart policies and the safe
shutdown order; launch stops nodes in parallel, each node stops its own outputs).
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
    config = os.path.join(share, 'config')

    def params(name: str) -> str:
        return os.path.join(config, f'{name}.yaml')

    profile = LaunchConfiguration('profile')
    sim = PythonExpression(["'", profile, "' == 'sim' or '", LaunchConfiguration('sim'),
                            "' == 'true'"])
    is_sim = IfCondition(sim)

    def pick(sim_value: str, lab_value) -> PythonExpression:
        return PythonExpression(["'", sim_value, "' if (", sim, ") else '", lab_value, "'"])

    def node(name: str, executable: str, extra: dict | None = None, **kwargs) -> Node:
        return Node(package='ctsdr', executable=executable, name=name, output='screen',
                    parameters=[params(name)] + ([extra] if extra else []), **kwargs)

    return LaunchDescription([
        DeclareLaunchArgument('profile', default_value='lab', choices=['sim', 'lab'],
                              description='lab: the real stage and ODiSI; sim: simulated'),
        DeclareLaunchArgument('sim', default_value='false', description='same as profile:=sim'),
        DeclareLaunchArgument('port', default_value='/dev/ttyUSB0',
                              description='lab: serial port of the drive Nano'),
        DeclareLaunchArgument('odisi_host', default_value='127.0.0.1',
                              description='lab: ODiSI control PC address'),
        DeclareLaunchArgument('rviz', default_value='false',
                              description='open RViz with config/ctsdr.rviz'),
        ExecuteProcess(cmd=[os.path.join(share, '..', '..', 'lib', 'ctsdr', 'sim_stage'),
                            '--config', params('sim_stage'), '--link', SIM_LINK],
                       condition=is_sim, output='screen'),
        node('mock_odisi', 'mock_odisi', condition=is_sim),
        node('bag_recorder', 'bag_recorder'),
        node('supervisor', 'supervisor'),
        node('odisi_node', 'odisi_node',
             {'host': pick('127.0.0.1', LaunchConfiguration('odisi_host'))}),
        node('shape_node', 'shape_node'),
        node('shape_world', 'shape_world'),
        node('sim_arm', 'sim_arm', condition=is_sim),
        node('drive_node', 'drive_node', {'port': pick(SIM_LINK, LaunchConfiguration('port'))}),
        Node(package='rviz2', executable='rviz2', name='rviz2', output='screen',
             arguments=['-d', os.path.join(config, 'ctsdr.rviz')],
             condition=IfCondition(LaunchConfiguration('rviz'))),
    ])
