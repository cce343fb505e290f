"""What every ctsdr node shares: typed parameter declaration and the main idiom.

It lives in ctsdr_shape because every wing may import ctsdr_shape (never each other).
A node that drives hardware puts it into a safe state in `destroy_node`, which `run`
calls on every way out: normal shutdown, SIGINT/SIGTERM, a configuration error and an
unhandled exception.
"""
from __future__ import annotations

import sys
from typing import Any, Callable

import rclpy
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def declare(node: Node, name: str, default: Any, description: str, read_only: bool = False, *,
            int_range: tuple[int, int] | None = None) -> Any:
    """Declare `name` with a descriptor (description with units, optional integer range)."""
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if int_range is not None:
        descriptor.integer_range = [IntegerRange(from_value=int_range[0],
                                                 to_value=int_range[1], step=1)]
    return node.declare_parameter(name, default, descriptor).value


def run(make_node: Callable[[], Node], prog: str, errors: tuple[type[BaseException], ...],
        args: list[str] | None = None) -> int:
    """Spin the node until shutdown; returns the exit code.

    A configuration error in `errors` is printed, not raised, and exits with 1 so a
    launch file or the demo sees the node fail.
    """
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except errors as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
