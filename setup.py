"""ament_python set-up for the ctsdr package (one ROS package, several Python packages)."""
from glob import glob

from setuptools import find_packages, setup

package_name = 'ctsdr'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    package_data={'ctsdr_shape': ['data/*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.rviz')),
        ('share/' + package_name + '/config/protocols', glob('config/protocols/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ctsdr developers',
    maintainer_email='ctsdr@example.org',
    description='CT-SDR: OFDR strain streaming, shape reconstruction and drive.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'ctsdr = ctsdr_tools.cli:main',
            'shape_node = ctsdr_shape.shape_node:main',
            'odisi_node = ctsdr_interrogator.odisi_node:main',
            'mock_odisi = ctsdr_interrogator.mock_odisi_node:main',
            'drive_node = ctsdr_drive.drive_node:main',
            'sim_stage = ctsdr_drive.sim_stage:main',
            'bag_recorder = ctsdr_bag.recorder_node:main',
            'bag_player = ctsdr_bag.player_node:main',
            'supervisor = ctsdr_tools.supervisor_node:main',
            'shape_world = ctsdr_tools.world_shape_node:main',
            'sim_arm = ctsdr_tools.sim_arm:main',
        ],
    },
)
