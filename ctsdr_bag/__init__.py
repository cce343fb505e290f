"""Trials on disk: crash-safe recording, replay, inspection, recovery and reprocessing of bags.

The tools floor: this package may import the wings (ctsdr_shape, ctsdr_interrogator,
ctsdr_drive), never the reverse. Everything but `*_node.py` and `ros_types.py` is free of
rclpy (reprocess and evaluate take shape_node's parameter table and per-frame bytes from
the ROS-free `ctsdr_shape.shape_config` and `ctsdr_shape.frame_output`), so the offline
commands run without DDS; command lines are in `verbs/`. The public ROS-free API is
exported here.
"""
from ctsdr_bag.errors import BagError
from ctsdr_bag.info import BagInfo, bag_info, format_info
from ctsdr_bag.player import PlayOptions, Playback
from ctsdr_bag.reading import open_bag
from ctsdr_bag.recorder import Recorder
from ctsdr_bag.recover import RecoveryReport, recover_bag
from ctsdr_bag.writer import BagWriter, WriterOptions

__all__ = ['BagError', 'BagInfo', 'BagWriter', 'PlayOptions', 'Playback', 'Recorder',
           'RecoveryReport', 'WriterOptions', 'bag_info', 'format_info', 'open_bag',
           'recover_bag']
