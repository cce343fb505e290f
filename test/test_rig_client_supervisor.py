"""RigClient waits for the supervisor's own view of the shapes, not only its own.

Found running the README's main job: after a tube change the trial runner saw the new
shape_node's shapes, spun the drill, and the supervisor, whose subscription DDS had not
yet matched to the new node, tripped `shape_timeout` at step 0 (`no shape for 3.053 s`).
Real rclpy and DDS in one process: a publisher stands in for the supervisor's
/diagnostics report (the contract of docs/safety.md), which is what the wait reads.
"""
from __future__ import annotations

import threading
import time

import pytest

rclpy = pytest.importorskip('rclpy')
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from ctsdr_tools.rig_client import RigClient, RigError  # noqa: E402


def _report(node, pub, age: str, conditions: str) -> None:
    values = {'shape age [s]': age, 'conditions': conditions}
    status = DiagnosticStatus(name='ctsdr supervisor: interlocks', hardware_id='supervisor',
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = node.get_clock().now().to_msg()
    pub.publish(array)


def test_waits_until_the_supervisor_reports_fresh_shapes(rclpy_context):
    # the test's own domain (conftest): another test's or run's supervisor on the base
    # domain would otherwise feed this wait its /diagnostics
    context = rclpy_context
    client = RigClient(context)
    sup = rclpy.create_node('fake_supervisor_diag', context=context)
    pub = sup.create_publisher(DiagnosticArray, '/diagnostics',
                               QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    state = {'conditions': 'shape_timeout: no shape for 3.053 s; 44 strain frames since'}
    done = threading.Event()

    def publish() -> None:
        while not done.is_set():
            _report(sup, pub, '3.053', state['conditions'])
            time.sleep(0.1)
    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        with pytest.raises(RigError, match='supervisor to see shapes'):
            client.wait_for_supervisor_shapes(timeout_s=2.0)
        state['conditions'] = ''
        started = time.monotonic()
        client.wait_for_supervisor_shapes(timeout_s=20.0)
        assert time.monotonic() - started < 20.0
    finally:
        done.set()
        thread.join()
        client.destroy()
        sup.destroy_node()
