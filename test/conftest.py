"""Shared test fixtures: DDS isolation for every test that starts ROS nodes.

Each test gets its own ROS_DOMAIN_ID (from a per-run base, so concurrent runs
on one machine rarely meet) and discovery stays on localhost. Subprocess nodes
get the same isolation through `ros_env`.
"""
from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path
from typing import Iterator

import pytest
from hypothesis import HealthCheck, settings

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Hypothesis on a loaded 2-core CI box: a single example can take longer than the default
# 200 ms deadline and data generation can trip too_slow, failing a test that found nothing.
# No deadline and no too_slow check for every test; a test that passes its own
# suppress_health_check list replaces this one, so such lists name too_slow as well.
settings.register_profile('ctsdr', deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile('ctsdr')

# Linux leaves domain ids 1..101 clear of the ephemeral port range.
_RUN_BASE = int(os.environ.get('ROS_DOMAIN_ID', str(os.getpid() % 100)))
_domain_counter = itertools.count()


def next_domain_id() -> int:
    return (_RUN_BASE + next(_domain_counter)) % 101 + 1


@pytest.fixture
def ros_domain_id() -> int:
    return next_domain_id()


@pytest.fixture
def ros_env(ros_domain_id: int) -> dict[str, str]:
    """Environment for node subprocesses, isolated like the in-process context."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(ros_domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture
def rclpy_context(ros_domain_id: int) -> Iterator[object]:
    """A private rclpy Context on the test's own domain."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)

