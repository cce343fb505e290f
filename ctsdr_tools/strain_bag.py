"""rosbag2 bags of strain messages (sensor_msgs/PointCloud2, strain contract) via rosbags.

The layout comes from `ctsdr_shape.strain_msg.frame_to_msg`, so bags carry
exactly what odisi_node publishes; rosbags' Jazzy typestore serialises it, so
no ROS installation is needed and `ros2 bag info/play` read the result. Storage:
sqlite3 by default (one .db3, rosbags' and many tools' common ground; Jazzy
reads it with its default plugins), mcap on request. Bag format version 9 (Jazzy).
"""
from __future__ import annotations

from pathlib import Path
from typing import Final, Iterable, Mapping

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.strain_msg import frame_to_msg, msg_to_frame

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
STORAGES = {'sqlite3': StoragePlugin.SQLITE3, 'mcap': StoragePlugin.MCAP}
BAG_VERSION: Final = 9      # Final: rosbags' Writer takes Literal[8, 9]


def frame_to_bag_msg(frame: StrainFrame):
    """StrainFrame -> rosbags PointCloud2 with the contract's layout."""
    msg = frame_to_msg(frame)
    types = TYPESTORE.types
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=msg.header.stamp.sec,
                                                   nanosec=msg.header.stamp.nanosec),
        frame_id=msg.header.frame_id)
    fields = [types['sensor_msgs/msg/PointField'](name=f.name, offset=f.offset,
                                                  datatype=f.datatype, count=f.count)
              for f in msg.fields]
    return types[POINTCLOUD2](header=header, height=msg.height, width=msg.width, fields=fields,
                              is_bigendian=msg.is_bigendian, point_step=msg.point_step,
                              row_step=msg.row_step,
                              data=np.frombuffer(bytes(msg.data), dtype=np.uint8),
                              is_dense=msg.is_dense)


def write_strain_bag(path: str | Path, streams: Mapping[str, Iterable[StrainFrame]], *,
                     storage: str = 'sqlite3') -> int:
    """Write each topic's frames, bag time = header stamp. Returns the message count."""
    count = 0
    with Writer(Path(path), version=BAG_VERSION, storage_plugin=STORAGES[storage]) as writer:
        for topic, frames in streams.items():
            connection = writer.add_connection(topic, POINTCLOUD2, typestore=TYPESTORE)
            for frame in frames:
                data = TYPESTORE.serialize_cdr(frame_to_bag_msg(frame), POINTCLOUD2)
                writer.write(connection, frame.stamp_ns, data)
                count += 1
    return count


def read_strain_bag(path: str | Path, topic: str) -> list[tuple[int, StrainFrame]]:
    """(bag time ns, frame) for every strain message on `topic`, in bag order."""
    out = []
    with Reader(Path(path)) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        for connection, bag_time, raw in reader.messages(connections=connections):
            msg = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
            out.append((bag_time, msg_to_frame(msg)))
    return out
