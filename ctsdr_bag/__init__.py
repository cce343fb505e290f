"""Trials on disk: crash-safe recording, replay, inspection, recovery and reprocessing of bags.

The tools floor: this package may import the wings (ctsdr_shape, ctsdr_interrogator,
ctsdr_drive), never the reverse. Everything but `*_node.py` and `ros_types.py` is free
of rclpy, so the offline commands run without DDS.
"""
from ctsdr_bag.errors import BagError

__all__ = ['BagError']
