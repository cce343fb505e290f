"""Reconstruction: exact integration, regions, invalid gauges, metrics."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ctsdr_shape.calibration import Calibration, LinearBeamModel, Provenance, paper_calibration
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.reconstruction import (FrameRefused, ReconstructionOptions, RefusalReason,
                                        RegionOfInterest, TipDirection, integrate_arcs,
                                        integrate_forward_euler, reconstruct)
from ctsdr_shape.trajectory import JTrajectory, shape_errors

PITCH_M = 0.00065
CAL = paper_calibration()


def fiber(n: int = 1000) -> np.ndarray:
    return np.arange(n) * PITCH_M


def strain_for(curvature_per_m: np.ndarray) -> np.ndarray:
    return CAL.strain_ue(curvature_per_m)


def arc_point(x0: float, y0: float, theta0: float, kappa: float, ds: float):
    """Analytic end of one arc, written independently of integrate_arcs."""
    if kappa == 0.0:
        return x0 + ds * math.cos(theta0), y0 + ds * math.sin(theta0), theta0
    theta1 = theta0 + kappa * ds
    return (x0 + (math.sin(theta1) - math.sin(theta0)) / kappa,
            y0 - (math.cos(theta1) - math.cos(theta0)) / kappa, theta1)


def test_ideal_arc_is_exact_where_euler_leaves_a_third_of_a_millimetre() -> None:
    s = fiber()
    region = RegionOfInterest(base_s_m=0.1, length_m=0.045)
    shape = reconstruct(s, strain_for(np.full(s.size, 1 / 0.039)), CAL, region)
    truth = JTrajectory(straight_m=0.0, radius_m=0.039).points_m(shape.arc_length_m)
    assert np.abs(shape.xy_m - truth).max() < 1e-9
    assert shape.arc_length_m[-1] == pytest.approx(0.045)
    assert shape.heading_rad[-1] == pytest.approx(0.045 / 0.039, abs=1e-9)
    x, y, _ = integrate_forward_euler(np.full(shape.n_points - 1, 1 / 0.039),
                                      np.diff(shape.arc_length_m))
    euler_tip_error = math.hypot(x[-1] - truth[-1, 0], y[-1] - truth[-1, 1])
    assert 0.30e-3 < euler_tip_error < 0.40e-3


# The closed-form reference cancels for |k| << 1e-3 (error ~1e-16 / k), so draw 0 or |k| >= 1e-3.
_CURVATURE = st.one_of(st.just(0.0), st.floats(1e-3, 80.0), st.floats(-80.0, -1e-3))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(_CURVATURE, st.floats(1e-5, 5e-3)), min_size=1, max_size=40))
def test_piecewise_arcs_are_exact(cells: list[tuple[float, float]]) -> None:
    kappa = np.array([k for k, _ in cells])
    ds = np.array([d for _, d in cells])
    x, y, heading = integrate_arcs(kappa, ds)
    px = py = theta = 0.0
    for i, (k, d) in enumerate(cells):
        px, py, theta = arc_point(px, py, theta, k, d)
        assert x[i + 1] == pytest.approx(px, abs=1e-9)
        assert y[i + 1] == pytest.approx(py, abs=1e-9)
        assert heading[i + 1] == pytest.approx(theta, abs=1e-12)


def test_j_trajectory_is_recovered_when_cells_align_with_the_bend() -> None:
    # gauges every 0.65 mm from 0; base halfway between gauges so cell bounds hit 15.6 mm
    s = fiber()
    base = s[600] - PITCH_M / 2
    plan = JTrajectory(straight_m=24 * PITCH_M, radius_m=0.050)
    arc_of_gauge = s - base
    strain = strain_for(plan.curvature_per_m(arc_of_gauge))
    shape = reconstruct(s, strain, CAL, RegionOfInterest(base, 69 * PITCH_M))
    assert shape.n_points == 70
    assert np.abs(shape.xy_m - plan.points_m(shape.arc_length_m)).max() < 1e-9


def test_tip_toward_smaller_s_walks_the_fiber_backwards() -> None:
    s = fiber()
    plan = JTrajectory(straight_m=24 * PITCH_M, radius_m=0.117, bend_sign=-1)
    forward_base = s[300] - PITCH_M / 2
    backward_base = s[800] + PITCH_M / 2
    region_length = 69 * PITCH_M
    forward = reconstruct(s, strain_for(plan.curvature_per_m(s - forward_base)), CAL,
                          RegionOfInterest(forward_base, region_length))
    backward = reconstruct(s, strain_for(plan.curvature_per_m(backward_base - s)), CAL,
                           RegionOfInterest(backward_base, region_length,
                                            TipDirection.DECREASING_S))
    truth = plan.points_m(backward.arc_length_m)
    assert backward.gauge_s_m[0] > backward.gauge_s_m[-1]
    assert np.abs(backward.xy_m - truth).max() < 1e-9
    assert np.abs(forward.xy_m - truth).max() < 1e-9
    assert backward.y_m[-1] < -1e-3


def test_isolated_invalid_gauges_are_bridged() -> None:
    s = fiber()
    region = RegionOfInterest(0.1, 0.045)
    strain = strain_for(np.full(s.size, 1 / 0.050))
    holey = strain.copy()
    first = int(np.searchsorted(s, 0.1))
    holey[[first, first + 10, first + 11, first + 40]] = np.nan
    clean = reconstruct(s, strain, CAL, region)
    bridged = reconstruct(s, holey, CAL, region)
    assert bridged.bridged_gauges == 4
    assert np.abs(bridged.xy_m - clean.xy_m).max() < 1e-9  # constant curvature: exact bridge


@pytest.mark.parametrize(('holes', 'reason'), [
    (range(5, 9), RefusalReason.GAP_TOO_LONG),
    (range(0, 69, 3), RefusalReason.TOO_MANY_INVALID),
    (range(0, 69), RefusalReason.TOO_MANY_INVALID),
])
def test_frames_with_too_many_invalid_gauges_are_refused(holes, reason) -> None:
    s = fiber()
    strain = strain_for(np.full(s.size, 1 / 0.050))
    first = int(np.searchsorted(s, 0.1))
    strain[[first + h for h in holes]] = np.nan
    with pytest.raises(FrameRefused) as info:
        reconstruct(s, strain, CAL, RegionOfInterest(0.1, 0.045))
    assert info.value.reason is reason


def test_region_outside_the_fiber_is_refused() -> None:
    s = fiber(100)
    with pytest.raises(FrameRefused, match='too_few_gauges'):
        reconstruct(s, np.zeros(s.size), CAL, RegionOfInterest(1.0, 0.045))


@pytest.mark.parametrize('region', [
    RegionOfInterest(base_s_m=0.5, length_m=1e300),        # tip_s_m = 1e300: far past the fiber
    RegionOfInterest(base_s_m=-5.0, length_m=5.5),         # exit_s_at_zero_m = -5: before it
    RegionOfInterest(base_s_m=0.61, length_m=0.045),       # the fiber ends at 0.6494 m, 5.6 mm short
    RegionOfInterest(base_s_m=0.02, length_m=0.045, tip_direction=TipDirection.DECREASING_S),
])
def test_region_the_gauges_do_not_cover_is_refused(region) -> None:
    """The end cells reach the region's ends: a region beyond the gauges would stretch the
    last gauge's curvature over it (found from outside: tip_s_m = 1e300 published a 7 m tip
    at level OK). Refused instead, naming the uncovered length."""
    s = fiber()
    with pytest.raises(FrameRefused) as info:
        reconstruct(s, strain_for(np.full(s.size, 20.0)), CAL, region)
    assert info.value.reason is RefusalReason.REGION_NOT_COVERED
    assert 'not covered' in str(info.value)


def test_region_ends_between_gauges_are_covered() -> None:
    """Region ends that fall between gauges (up to a pitch from one) are normal."""
    s = fiber()
    for base in (0.1, 0.1 + PITCH_M / 2, 0.1 + 0.99 * PITCH_M):
        shape = reconstruct(s, strain_for(np.full(s.size, 25.0)), CAL,
                            RegionOfInterest(base_s_m=base, length_m=0.045))
        assert math.isclose(shape.arc_length_m[-1], 0.045)
    # the fiber's last gauge 0.3 mm before the region end is still covered
    shape = reconstruct(s, strain_for(np.full(s.size, 25.0)), CAL,
                        RegionOfInterest(base_s_m=s[-1] + 0.0003 - 0.045, length_m=0.045))
    assert math.isclose(shape.arc_length_m[-1], 0.045)


def test_unordered_positions_are_refused() -> None:
    s = fiber(200)
    s[50] = np.nan
    with pytest.raises(FrameRefused, match='bad_gauge_positions'):
        reconstruct(s, np.zeros(s.size), CAL, RegionOfInterest(0.01, 0.045))


def test_smoothing_averages_curvature() -> None:
    linear = Calibration(LinearBeamModel(1e-4), LinearBeamModel(1e-4), Provenance('d', 's'))
    s = fiber(300)
    strain = np.zeros(s.size)
    strain[100] = 700.0  # a single spike of curvature 7 1/m
    region = RegionOfInterest(s[90] - PITCH_M / 2, 20 * PITCH_M)
    raw = reconstruct(s, strain, linear, region)
    smooth = reconstruct(s, strain, linear, region,
                         options=ReconstructionOptions(smoothing_window=5))
    assert raw.curvature_per_m.max() == pytest.approx(7.0)
    assert smooth.curvature_per_m.max() == pytest.approx(7.0 / 5)
    # a moving average keeps the total turn
    assert smooth.heading_rad[-1] == pytest.approx(raw.heading_rad[-1])


def test_metrics_against_hand_computed_values() -> None:
    truth = np.array([[0.0, 0.0], [0.010, 0.0], [0.020, 0.0], [0.030, 0.0]])
    measured = truth + np.array([[0.0, 0.0], [0.0, 0.001], [0.0003, 0.0004], [0.0, -0.002]])
    errors = shape_errors(measured, truth, length_m=0.045)
    assert errors.tip_error_m == pytest.approx(0.002)
    assert errors.shape_error_m == pytest.approx((0.0 + 0.001 + 0.0005 + 0.002) / 4)
    assert errors.tip_error_pct == pytest.approx(100 * 0.002 / 0.045)
    assert errors.shape_error_pct == pytest.approx(100 * 0.000875 / 0.045)


def test_paper_table_percentages_follow_from_a_45_mm_instrument() -> None:
    # Table I: R39 tip error 1.32 mm is 2.92 %, shape error 0.41 mm is 0.92 %
    errors = shape_errors(np.array([[0.0, 0.00132]]), np.array([[0.0, 0.0]]), length_m=0.045)
    assert errors.tip_error_pct == pytest.approx(2.93, abs=0.01)


def test_metrics_reject_mismatched_inputs() -> None:
    with pytest.raises(ShapeError, match='matching non-empty'):
        shape_errors(np.zeros((3, 2)), np.zeros((4, 2)), length_m=0.045)


def test_j_trajectory_geometry() -> None:
    plan = JTrajectory(straight_m=0.015, radius_m=0.039)
    quarter = 0.015 + 0.039 * math.pi / 2
    np.testing.assert_allclose(plan.points_m(np.array([0.0, 0.015, quarter])),
                               [[0, 0], [0.015, 0], [0.054, 0.039]], atol=1e-15)
    straight = JTrajectory(straight_m=0.015)
    np.testing.assert_allclose(straight.points_m(np.array([0.045])), [[0.045, 0.0]])
    with pytest.raises(ShapeError, match='radius_m = -1'):
        JTrajectory(0.015, -1.0)


@pytest.mark.parametrize('value', [1e30, 3.4e38, -2.5e4, np.inf, -np.inf])
def test_strain_beyond_the_plausibility_bound_refuses_the_frame(value) -> None:
    """A fiber breaks long before 2 % strain: such a reading is a broken producer, not a
    shape, and must never become an absurd but finite pose."""
    s = fiber()
    strain = strain_for(np.full(s.size, 1 / 0.050))
    strain[int(np.searchsorted(s, 0.1)) + 7] = value
    with pytest.raises(FrameRefused) as info:
        reconstruct(s, strain, CAL, RegionOfInterest(0.1, 0.045))
    assert info.value.reason is RefusalReason.IMPLAUSIBLE_STRAIN
    assert 'max_abs_strain_ue' in str(info.value)


def test_the_plausibility_bound_is_the_region_only_and_configurable() -> None:
    s = fiber()
    strain = strain_for(np.full(s.size, 1 / 0.050))
    strain[0] = 1e30                                       # outside the region: no matter
    reconstruct(s, strain, CAL, RegionOfInterest(0.1, 0.045))
    strain[int(np.searchsorted(s, 0.1)) + 7] = 19_000.0    # inside, under the bound
    reconstruct(s, strain, CAL, RegionOfInterest(0.1, 0.045))
    with pytest.raises(FrameRefused, match='implausible_strain'):
        reconstruct(s, strain, CAL, RegionOfInterest(0.1, 0.045),
                    options=ReconstructionOptions(max_abs_strain_ue=10_000.0))
    with pytest.raises(ShapeError, match='max_abs_strain_ue'):
        ReconstructionOptions(max_abs_strain_ue=0.0)
