"""What every ctsdr node shares: typed parameter declaration, /diagnostics status, main idiom.

It lives in ctsdr_shape because every wing may import ctsdr_shape (never each other).
A node that drives hardware puts it into a safe state in `destroy_node`, which `run`
calls on every way out: normal shutdown, SIGINT/SIGTERM, a configuration error and an
unhandled exception.
"""
from __future__ import annotations

import gc

import sys
from typing import Any, Callable, Mapping

import rclpy
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterImmutableException)
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node

from ctsdr_shape.health import HealthReport


def describe(description: str, *, read_only: bool = False,
             float_range: tuple[float, float] | None = None,
             int_range: tuple[int, int] | None = None) -> ParameterDescriptor:
    """A ParameterDescriptor: description (with units), read_only, optional closed range.

    A range is enforced by rclpy on every set, so a value outside it never reaches the
    node's own validation.
    """
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if float_range is not None:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(float_range[0]), to_value=float(float_range[1]), step=0.0)]
    if int_range is not None:
        descriptor.integer_range = [IntegerRange(from_value=int(int_range[0]),
                                                 to_value=int(int_range[1]), step=1)]
    return descriptor


def declare(node: Node, name: str, default: Any, description: str, *, read_only: bool = False,
            float_range: tuple[float, float] | None = None,
            int_range: tuple[int, int] | None = None) -> Any:
    """Declare `name` with a typed default and its descriptor; returns the value in force."""
    descriptor = describe(description, read_only=read_only, float_range=float_range,
                          int_range=int_range)
    return node.declare_parameter(name, default, descriptor).value


def diagnostic_status(report: HealthReport, *, name: str, hardware_id: str,
                      values: Mapping[str, object] | None = None) -> DiagnosticStatus:
    """A FrameHealth report (plus the node's own `values`, same key style) as a status."""
    merged = dict(report.values)
    merged.update({k: str(v) for k, v in (values or {}).items()})
    return DiagnosticStatus(level=bytes([int(report.level)]), name=name,
                            message=report.message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in merged.items()])


PARAMETER_ERRORS = (InvalidParameterTypeException, InvalidParameterValueException,
                    ParameterImmutableException)
"""What rclpy raises while declaring a parameter whose configured value it refuses."""


def _one_line(exc: BaseException) -> str:
    """rcl's messages span lines and end in C source locations (', at /project/src/...')."""
    text = ' '.join(str(exc).split())
    return text.split(', at /', 1)[0]


def run(make_node: Callable[[], Node], prog: str, errors: tuple[type[BaseException], ...],
        args: list[str] | None = None) -> int:
    """Spin the node until shutdown; returns the exit code.

    A configuration error in `errors` is printed, not raised, and exits with 1 so a
    launch file or the demo sees the node fail.

    A SIGINT/SIGTERM shuts the context down from rclpy's signal handler; when that lands
    between spin's `context.ok()` and the executor building its wait set, spin raises
    RCLError ("failed to initialize wait set: the given context is not valid",
    ros2/rclpy#398). That is still a normal shutdown (exit 0); an RCLError while the
    context is still valid is a real failure and is raised.
    """
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as exc:
        # rcl refuses the command line itself: a params file it cannot open or parse.
        print(f'{prog}: {_one_line(exc)}', file=sys.stderr)
        return 1
    node = None
    code = 0
    refused: tuple[type[BaseException], ...] = (*errors, *PARAMETER_ERRORS)
    try:
        node = make_node()
        # Everything built so far (numpy, rclpy, scipy, the node) lives as long as the
        # process: move it out of the collector's reach, so that a full (gen 2) collection
        # mid-run scans only what was made since, not the ~10^5 import-time objects
        # (docs/bringup.md, "Inter-shape gaps": full collections were 27-82 ms mid-run per node).
        gc.freeze()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        if rclpy.ok():
            raise
    except refused as exc:
        # PARAMETER_ERRORS: a value of the wrong type or out of its declared range, from a
        # params file or -p: the user's configuration, not a bug, so one line too.
        print(f'{prog}: {_one_line(exc)}', file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
