"""Native ROS 2 installs: `ros2 launch ctsdr sim_arm.launch.py [params_file:=...]`."""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory('ctsdr'), 'config',
                                  'sim_arm.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='sim_arm parameter YAML'),
        Node(package='ctsdr', executable='sim_arm', name='sim_arm', output='screen',
             parameters=[LaunchConfiguration('params_file')]),
    ])
