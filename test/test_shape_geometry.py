"""Insertion-aware shape: rig geometry, the deployed shape in ctsdr_base, per-step errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ctsdr_interrogator.mock_odisi import ModelConfig, build_model
from ctsdr_shape.calibration import paper_calibration
from ctsdr_shape.errors import ShapeError
from ctsdr_shape.geometry import (InsertionGeometry, InsertionProblem, InsertionTracker,
                                  InsertionUnavailable, plan_points_in_base)
from ctsdr_shape.pipeline import ShapeConfig, ShapePipeline
from ctsdr_shape.reconstruction import RegionOfInterest, TipDirection
from ctsdr_shape.strain import StrainFrame
from ctsdr_shape.trajectory import JTrajectory

CAL = paper_calibration()
GEOMETRY = InsertionGeometry()   # tip at s = 0.445 m, exit at 0.445 - q, 50 mm travel


def pipeline_for(radius_m: float) -> ShapePipeline:
    return ShapePipeline(CAL, ShapeConfig(region=RegionOfInterest(0.400, 0.045),
                                          plan=JTrajectory(0.015, radius_m),
                                          geometry=GEOMETRY))


def mock_frame(radius_m: float, insertion_m: float, *, ideal: bool = True) -> StrainFrame:
    model = build_model(ModelConfig(ideal=ideal, tube_radius_m=radius_m))
    strain, quality = model.measure(insertion_m)
    return StrainFrame.create(stamp_ns=0, frame_id='f', s_m=model.positions_m,
                              strain_ue=strain, quality=quality)


def test_geometry_moves_the_exit_along_the_fiber() -> None:
    assert GEOMETRY.exit_s_m(0.0) == pytest.approx(0.445)
    assert GEOMETRY.exit_s_m(0.030) == pytest.approx(0.415)
    assert GEOMETRY.deployed_m(0.030) == pytest.approx(0.030)
    assert GEOMETRY.deployed_m(-0.002) == 0.0 and GEOMETRY.deployed_region(0.0) is None
    region = GEOMETRY.deployed_region(0.020)
    assert region.base_s_m == pytest.approx(0.425) and region.length_m == pytest.approx(0.020)
    # Fig. 6A's axis: negative inside the guide, 0 at the exit, d at the tip
    np.testing.assert_allclose(GEOMETRY.position_from_exit_m(np.array([0.40, 0.425, 0.445]),
                                                             0.020), [-0.025, 0.0, 0.020])
    # a tip that starts 5 mm inside the guide, fiber running toward smaller s
    reverse = InsertionGeometry(tip_s_m=0.100, exit_s_at_zero_m=0.095, travel_m=0.05,
                                tip_direction=TipDirection.DECREASING_S)
    assert reverse.deployed_m(0.004) == 0.0
    assert reverse.deployed_m(0.030) == pytest.approx(0.025)
    assert reverse.deployed_region(0.030).base_s_m == pytest.approx(0.125)
    with pytest.raises(ShapeError, match='travel_m = 0'):
        InsertionGeometry(travel_m=0.0)
    with pytest.raises(ShapeError, match='tip_s_m = nan'):
        InsertionGeometry(tip_s_m=math.nan)


@pytest.mark.parametrize('tip_s_m, exit_s_at_zero_m', [
    (0.445, 1e308),          # the exit never reaches the tip: nothing ever deploys
    (0.445, 0.5),            # 55 mm behind the tip, the stage travels 50 mm
])
def test_geometry_that_never_deploys_is_refused(tip_s_m: float, exit_s_at_zero_m: float) -> None:
    """Found from outside: exit_s_at_zero_m = 1e308 was accepted, and shape_node then
    published the single exit point at every insertion with /diagnostics OK."""
    with pytest.raises(ShapeError, match='never deploys'):
        InsertionGeometry(tip_s_m=tip_s_m, exit_s_at_zero_m=exit_s_at_zero_m, travel_m=0.05)


def test_plan_in_base_puts_the_straight_run_behind_the_exit() -> None:
    plan = JTrajectory(0.015, 0.039)
    xy = plan_points_in_base(plan, np.array([-0.015, -0.005, 0.0]))
    np.testing.assert_allclose(xy, [[-0.015, 0.0], [-0.005, 0.0], [0.0, 0.0]], atol=1e-15)
    tip = plan_points_in_base(plan, np.array([0.039 * math.pi / 2]))[0]
    np.testing.assert_allclose(tip, [0.039, 0.039], atol=1e-12)   # a quarter circle


@pytest.mark.parametrize('radius_m', [0.039, 0.050, 0.117, math.inf])
def test_ideal_sensor_gives_zero_error_at_every_insertion_step(radius_m: float) -> None:
    # The issue's measurement: the fiber-fixed view read 11.35 / 11.00 / 8.50 mm of tip
    # error at 10 / 20 / 30 mm with an ideal sensor and R39. The deployed view is exact.
    pipeline = pipeline_for(radius_m)
    tips = []
    for step_m in (0.010, 0.020, 0.030, 0.040, 0.050):
        result = pipeline.process_deployed(mock_frame(radius_m, step_m), step_m)
        assert result.deployed_m == pytest.approx(step_m)
        assert result.shape.arc_length_m[-1] == pytest.approx(step_m)
        assert result.errors.tip_error_m < 1e-9 and result.errors.shape_error_m < 1e-9
        assert result.errors.length_m == pytest.approx(step_m)
        assert result.shape.x_m[0] == 0.0 and result.shape.heading_rad[0] == 0.0
        tips.append(result.shape.xy_m[-1])
    # the tip advances with insertion (and bends further for a curved tube)
    assert all(b[0] > a[0] for a, b in zip(tips, tips[1:]))
    if math.isfinite(radius_m):
        assert all(b[1] > a[1] for a, b in zip(tips, tips[1:]))


def test_fiber_view_reproduces_the_issue_symptom_the_deployed_view_fixes_it() -> None:
    # The old view compares the 45 mm ending at the fiber's tip with the whole plan.
    pipeline = pipeline_for(0.039)
    frame = mock_frame(0.039, 0.010)
    fiber = pipeline.process(frame)
    assert fiber.errors.tip_error_m > 5e-3
    assert pipeline.process_deployed(frame, 0.010).errors.tip_error_m < 1e-9


def test_sensitivity_loss_shows_as_error_growing_with_insertion() -> None:
    pipeline = pipeline_for(0.039)
    errors = [pipeline.process_deployed(mock_frame(0.039, q, ideal=False), q).errors.tip_error_m
              for q in (0.010, 0.030, 0.050)]
    assert 0.0 < errors[0] < errors[1] < errors[2] < 0.01


def test_nothing_deployed_is_the_exit_point_and_out_of_travel_is_refused() -> None:
    pipeline = pipeline_for(0.050)
    result = pipeline.process_deployed(mock_frame(0.050, 0.0), 0.0)
    assert result.shape.n_points == 1 and result.errors is None and result.deployed_m == 0.0
    with pytest.raises(InsertionUnavailable, match='insertion_out_of_travel') as info:
        pipeline.process_deployed(mock_frame(0.050, 0.050), 0.060)
    assert info.value.problem is InsertionProblem.OUT_OF_TRAVEL
    assert pipeline.counters.refused_deployed['insertion_out_of_travel'] == 1
    assert pipeline.counters.deployed_out == 1


def test_tracker_refuses_unknown_nan_and_stale_insertion() -> None:
    tracker = InsertionTracker(stale_after_s=0.5)
    with pytest.raises(InsertionUnavailable, match='insertion_unknown: no joint state'):
        tracker.insertion_m(0)
    assert not tracker.update(['ctsdr_drill'], [1.0], 0)              # not our joint
    assert tracker.update(['ctsdr_drill', 'ctsdr_insertion'], [0.0, 0.02], 1_000_000_000)
    assert tracker.insertion_m(1_400_000_000) == 0.02
    with pytest.raises(InsertionUnavailable, match='insertion_stale: .* 0.60 s old') as info:
        tracker.insertion_m(1_600_000_000)
    assert info.value.problem is InsertionProblem.STALE
    assert not tracker.update(['ctsdr_insertion'], [math.nan], 1_700_000_000)
    with pytest.raises(InsertionUnavailable, match='position is nan'):
        tracker.insertion_m(1_700_000_001)               # NaN is unknown, not the old value
    assert not tracker.update(['ctsdr_insertion'], [], 1_800_000_000)
    with pytest.raises(InsertionUnavailable, match='position is missing'):
        tracker.insertion_m(1_800_000_001)
    fixed = InsertionTracker(fixed_insertion_m=0.03)
    assert fixed.insertion_m(10**18) == 0.03
    with pytest.raises(ShapeError, match='fixed insertion nan'):
        InsertionTracker(fixed_insertion_m=math.nan)


@pytest.mark.parametrize('insertion_m', [1e-5, 0.0003, 0.0007, 0.00125])
def test_the_first_millimetres_out_of_the_guide_give_a_straight_shape_not_a_refusal(
        insertion_m: float) -> None:
    # Every insertion starts here: fewer than three gauges (0.65 mm apart) have left the
    # guide. A refusal would blank the shape and trip the supervisor's shape timeout at the
    # start of every step (seen on the simulated rig). Drawn straight, the error is what
    # an arc of that length bends away from its chord, a few hundredths of a millimetre.
    pipeline = pipeline_for(0.039)
    result = pipeline.process_deployed(mock_frame(0.039, insertion_m), insertion_m)
    assert result.shape.arc_length_m[-1] == pytest.approx(insertion_m)
    assert result.shape.x_m[-1] == pytest.approx(insertion_m) and result.shape.y_m[-1] == 0.0
    assert result.errors.tip_error_m < insertion_m ** 2 / (2 * 0.039) + 1e-9
    assert pipeline.counters.refused_deployed == {}


def test_a_long_stretch_without_gauges_is_still_refused() -> None:
    # Only a stretch shorter than three spacings of the fiber's own gauges is drawn
    # straight; a fiber that ends before the tip is refused as before.
    pipeline = pipeline_for(0.039)
    frame = mock_frame(0.039, 0.030)
    cut = frame.s_m < 0.420
    short = StrainFrame.create(stamp_ns=0, frame_id='f', s_m=frame.s_m[cut],
                               strain_ue=frame.strain_ue[cut])
    with pytest.raises(Exception, match='too_few_gauges|region_not_covered'):
        pipeline.process_deployed(short, 0.010)


def test_a_reused_region_layout_follows_the_positions_and_the_region() -> None:
    """The pipeline reuses the last frame's region layout only while the positions and
    the region are the same: a fiber whose positions change, or a new insertion, is shaped
    from its own positions, and bad positions are refused after good ones."""
    from ctsdr_shape.reconstruction import FrameRefused, RefusalReason, reconstruct

    pipeline = pipeline_for(0.050)
    frame = mock_frame(0.050, 0.030)
    first = pipeline.process_deployed(frame, 0.030).shape
    again = pipeline.process_deployed(frame, 0.030).shape
    np.testing.assert_array_equal(first.x_m, again.x_m)
    # the same strain read at positions 0.2 mm further along the fiber
    moved = StrainFrame.create(stamp_ns=0, frame_id='f', s_m=frame.s_m + 0.0002,
                               strain_ue=frame.strain_ue, quality=frame.quality)
    for insertion_m in (0.030, 0.031):
        got = pipeline.process_deployed(moved, insertion_m).shape
        want = ShapePipeline(CAL, pipeline.config).process_deployed(moved, insertion_m).shape
        np.testing.assert_array_equal(got.gauge_s_m, want.gauge_s_m)
        np.testing.assert_array_equal(got.x_m, want.x_m)
        np.testing.assert_array_equal(got.arc_length_m, want.arc_length_m)
    region = RegionOfInterest(0.400, 0.045)
    plain = reconstruct(moved.s_m, moved.strain_ue, CAL, region)
    np.testing.assert_array_equal(pipeline.process(moved).shape.y_m, plain.y_m)
    bad = moved.s_m.copy()
    bad[10] = bad[9]
    unordered = StrainFrame.create(stamp_ns=0, frame_id='f', s_m=bad,
                                   strain_ue=frame.strain_ue, quality=frame.quality)
    with pytest.raises(FrameRefused) as refused:
        pipeline.process(unordered)
    assert refused.value.reason is RefusalReason.BAD_POSITIONS
    assert pipeline.counters.refused == {RefusalReason.BAD_POSITIONS.value: 1}
