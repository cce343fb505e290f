"""Helpers for the bag tests: strain messages, a recorder subprocess, reading bags back."""
from __future__ import annotations

import resource
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from ctsdr_bag.layout import make_qos
from ctsdr_shape.strain import StrainFrame
from ctsdr_tools.strain_bag import TYPESTORE, frame_to_bag_msg

POINTCLOUD2 = 'sensor_msgs/msg/PointCloud2'


def strain_frame(gauges: int, stamp_ns: int, *, seed: int = 0,
                 base_s_m: float = 0.38) -> StrainFrame:
    """A bending-like frame: smooth strain along a 0.65 mm gauge pitch, NaN-free."""
    s_m = base_s_m + np.arange(gauges) * 0.00065
    rng = np.random.default_rng(seed)
    strain = 400.0 * np.sin(np.linspace(0.0, 3.0, gauges)) + rng.normal(0.0, 3.0, gauges)
    return StrainFrame.create(stamp_ns=stamp_ns, frame_id='ctsdr_fiber', s_m=s_m,
                              strain_ue=strain)


def header_stamp_ns(raw: bytes) -> int:
    """header.stamp of a serialized message whose first field is a std_msgs/Header."""
    sec, nanosec = struct.unpack_from('<iI', raw, 4)
    return sec * 1_000_000_000 + nanosec


def start_recorder(env: dict[str, str], folder: Path, *, extra: dict[str, str] | None = None,
                   log: Path, file_size_limit: int | None = None) -> subprocess.Popen:
    params = {'output_folder': str(folder), 'trial_id': 'test', 'discovery_period_s': '0.2',
              'parameter_nodes': "['none']", **(extra or {})}
    argv = [sys.executable, '-m', 'ctsdr_bag.recorder_node', '--ros-args']
    for name, value in params.items():
        argv += ['-p', f'{name}:={value}']

    def limit() -> None:
        if file_size_limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))

    return subprocess.Popen(argv, env=env, stdout=open(log, 'wb'), stderr=subprocess.STDOUT,
                            preexec_fn=limit)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
    return proc.returncode


def wait_for(condition: Callable[[], bool], timeout_s: float, spin=None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        if spin is not None:
            spin(0.05)
        else:
            time.sleep(0.05)
    return condition()


def recorder_status(node, executor, predicate, timeout_s: float):
    """(whether a bag_recorder /diagnostics status met `predicate` in time, all seen)."""
    from diagnostic_msgs.msg import DiagnosticArray
    seen = []
    sub = node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: seen.extend(
        s for s in m.status if s.name.startswith('bag_recorder')), 10)
    try:
        ok = wait_for(lambda: any(predicate(s) for s in seen), timeout_s,
                      spin=lambda t: executor.spin_once(timeout_sec=t))
        return ok, seen
    finally:
        node.destroy_subscription(sub)


def wait_received(node, executor, count: int, timeout_s: float = 20.0,
                  key: str = 'received') -> None:
    """Until the recorder's /diagnostics say it has taken `count` messages (`key`)."""
    ok, seen = recorder_status(node, executor, lambda s: int(
        {kv.key: kv.value for kv in s.values}.get(key, '0')) >= count, timeout_s)
    assert ok, (count, [{kv.key: kv.value for kv in s.values}.get(key) for s in seen])


def only_bag(folder: Path) -> Path:
    bags = [p for p in folder.iterdir() if p.is_dir()]
    assert len(bags) == 1, bags
    return bags[0]


def read_topic(bag: Path, topic: str) -> list[tuple[int, bytes]]:
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, bytes(raw)) for _, t, raw in reader.messages(connections=conns)]




PERIOD_NS = 32_000_000


def strain_bytes(gauges: int, stamp_ns: int) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(frame_to_bag_msg(strain_frame(gauges, stamp_ns)),
                                         POINTCLOUD2))


def string_bytes(text: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types['std_msgs/msg/String'](data=text),
                                         'std_msgs/msg/String'))


def ros2_record_layout_bag(path: Path, storage: str, *, frames: int = 20,
                           skip: tuple[int, ...] = ()) -> list[int]:
    """A bag in the layout `ros2 bag record` writes (v9, offered_qos_profiles, / names)."""
    plugin = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}[storage]
    stamps = []
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        strain = writer.add_connection('/strain', POINTCLOUD2, typestore=TYPESTORE,
                                       offered_qos_profiles=[make_qos(reliable=True)])
        state = writer.add_connection('/odisi_node/state', 'std_msgs/msg/String',
                                      typestore=TYPESTORE, offered_qos_profiles=[
                                          make_qos(reliable=True, transient_local=True)])
        writer.write(state, 1_000_000_000, string_bytes('measuring'))
        for i in range(frames):
            if i in skip:
                continue
            stamp = 1_000_000_000 + i * PERIOD_NS
            writer.write(strain, stamp + 1000, strain_bytes(460, stamp))
            stamps.append(stamp)
    # rosbag2 names split files <bag>_<n>.<ext> and says ros_distro: jazzy
    ext = 'mcap' if storage == 'mcap' else 'db3'
    (path / f'{path.name}.{ext}').rename(path / f'{path.name}_0.{ext}')
    meta = path / 'metadata.yaml'
    meta.write_text(meta.read_text().replace(f'{path.name}.{ext}', f'{path.name}_0.{ext}')
                    .replace('ros_distro: rosbags', 'ros_distro: jazzy'))
    return stamps


