"""shape_node's parameters without ROS: the table, and values -> pipeline config, tracker.

The node declares these (`ctsdr_shape.shape_node` turns each `ParameterInfo` into a
ParameterDescriptor); offline tools (`ctsdr reprocess`, `ctsdr evaluate`) build the same
pipeline and insertion tracker from the same values without importing rclpy.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

from ctsdr_shape.calibration import Calibration, load_calibration, paper_calibration
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.geometry import InsertionGeometry, InsertionTracker
from ctsdr_shape.pipeline import ShapeConfig
from ctsdr_shape.reconstruction import ReconstructionOptions, RegionOfInterest, TipDirection
from ctsdr_shape.trajectory import JTrajectory


class ParameterInfo(NamedTuple):
    """What a ParameterDescriptor says, as plain data."""

    description: str
    read_only: bool = False
    float_range: tuple[float, float] | None = None
    int_range: tuple[int, int] | None = None


def info(description: str, *, read_only: bool = False,
         float_range: tuple[float, float] | None = None,
         int_range: tuple[int, int] | None = None) -> ParameterInfo:
    return ParameterInfo(description, read_only, float_range, int_range)


SHAPE_PARAMETERS: tuple[tuple[str, object, ParameterInfo], ...] = (
    ('calibration_file', '', info(
        "calibration YAML (see docs/shape.md); '' = the paper's calibration shipped with ctsdr")),
    ('base_s_m', 0.400, info(
        'fiber position of the instrument base (origin of the shape frame) [m]')),
    ('length_m', 0.045, info('instrument length reconstructed from the base [m]',
                             float_range=(1e-4, 100.0))),
    ('tip_direction', 'increasing_s', info(
        "which way the tip lies along the fiber from the base: 'increasing_s' or "
        "'decreasing_s'")),
    ('frame_id', 'ctsdr_base', info(
        'frame of the deployed shape, fixed to the CT-SDR body: origin at the guide tube exit, '
        '+x along the guide, x-y bending plane')),
    ('fiber_frame_id', 'ctsdr_fiber_base', info(
        'frame of shape_fiber: origin at base_s_m on the fiber, riding with the drill')),
    ('tip_s_m', 0.445, info('fiber position of the instrument tip [m]')),
    ('exit_s_at_zero_m', 0.445, info(
        'fiber position of the guide tube exit at zero stage insertion [m]')),
    ('travel_m', 0.050, info(
        'stage travel: how far the NiTi tube leaves the guide [m]; insertions beyond it '
        '(1 mm tolerance) are refused', float_range=(1e-4, 10.0))),
    ('insertion_source', 'joint_states', info(
        "where the insertion comes from: 'joint_states' or 'fixed' (fixed_insertion_m)")),
    ('fixed_insertion_m', 0.0, info(
        "stage insertion used when insertion_source is 'fixed' [m]")),
    ('insertion_joint', 'ctsdr_insertion', info('insertion joint in joint_states')),
    ('joint_states_timeout_s', 0.5, info(
        'a joint state older than this is stale: no deployed shape [s]',
        float_range=(0.001, 3600.0))),
    ('max_bridge_gauges', 3, info(
        'longest run of invalid (NaN) gauges bridged by interpolation', int_range=(0, 1000))),
    ('max_invalid_fraction', 0.2, info(
        'frames with a larger share of invalid gauges in the region are refused',
        float_range=(0.0, 1.0))),
    ('max_abs_strain_ue', 20_000.0, info(
        'plausibility bound [microstrain]: a frame with a region gauge beyond it is refused '
        '(a fiber breaks long before 2 %)', float_range=(1.0, 1e6))),
    ('smoothing_window', 1, info(
        'moving-average width over curvature, in gauges (1 = off)', int_range=(1, 1001))),
    ('planned_enabled', False, info(
        'compare with a planned J-trajectory and publish tip_error / shape_error')),
    ('planned_straight_m', 0.015, info(
        'planned straight run before the arc [m]', float_range=(0.0, 100.0))),
    ('planned_radius_m', 0.0, info(
        'planned arc radius [m] (the NiTi tube); 0 = straight (R-infinity)',
        float_range=(0.0, 1000.0))),
    ('planned_bend_sign', 1, info('planned bend toward +y (1) or -y (-1)',
                                  int_range=(-1, 1))),
    ('stale_timeout_s', 1.0, info(
        'diagnostics warn when no strain arrived for this long [s]', float_range=(0.01, 3600.0))),
    ('diagnostics_period_s', 1.0, info('period of /diagnostics [s]', read_only=True,
                                       float_range=(0.05, 60.0))),
)



def config_from_values(values: dict[str, Any]) -> ShapeConfig:
    """Parameter values -> ShapeConfig; raises ShapeError naming a bad value."""
    try:
        tip = TipDirection(values['tip_direction'])
    except ValueError:
        raise ShapeError(f"tip_direction = {values['tip_direction']!r}: expected "
                         "'increasing_s' or 'decreasing_s'") from None
    region = RegionOfInterest(base_s_m=float(values['base_s_m']),
                              length_m=float(values['length_m']), tip_direction=tip)
    options = ReconstructionOptions(max_bridge_gauges=int(values['max_bridge_gauges']),
                                    max_invalid_fraction=float(values['max_invalid_fraction']),
                                    smoothing_window=int(values['smoothing_window']),
                                    max_abs_strain_ue=float(values['max_abs_strain_ue']))
    geometry = InsertionGeometry(tip_s_m=float(values['tip_s_m']),
                                 exit_s_at_zero_m=float(values['exit_s_at_zero_m']),
                                 travel_m=float(values['travel_m']), tip_direction=tip)
    plan = None
    if values['planned_enabled']:
        radius = float(values['planned_radius_m'])
        if int(values['planned_bend_sign']) == 0:
            raise ShapeError('planned_bend_sign = 0: expected 1 or -1')
        plan = JTrajectory(straight_m=float(values['planned_straight_m']),
                           radius_m=math.inf if radius == 0.0 else radius,
                           bend_sign=int(values['planned_bend_sign']))
    return ShapeConfig(region=region, options=options, plan=plan, geometry=geometry)


def tracker_from_values(values: dict[str, Any],
                        previous: InsertionTracker | None = None) -> InsertionTracker:
    """Parameter values -> InsertionTracker (keeping what `previous` has seen)."""
    source = values['insertion_source']
    if source not in ('joint_states', 'fixed'):
        raise ShapeError(f"insertion_source = {source!r}: expected 'joint_states' or 'fixed'")
    fixed = float(values['fixed_insertion_m']) if source == 'fixed' else None
    if fixed is not None and not math.isfinite(fixed):
        raise ShapeError(f'fixed_insertion_m = {fixed!r}: expected a finite insertion [m]')
    settings: dict[str, Any] = {'joint_name': str(values['insertion_joint']),
                                'stale_after_s': float(values['joint_states_timeout_s']),
                                'fixed_insertion_m': fixed}
    return (previous.reconfigured(**settings) if previous is not None
            else InsertionTracker(**settings))


def calibration_from_value(path: str) -> Calibration:
    return paper_calibration() if not path else load_calibration(path)


def default_values() -> dict[str, Any]:
    """Every shape_node parameter at its default."""
    return {name: default for name, default, _ in SHAPE_PARAMETERS}
