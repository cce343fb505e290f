"""The mock's physical model: inverse calibration, the paper's effects, layout, faults."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.mock_odisi import Fault, ScheduledFault
from ctsdr_interrogator.mock_sources import ModelConfig, ModelSource, build_model
from ctsdr_interrogator.sensing_model import (Effects, FiberLayout, scripted_insertion_m,
                                              tube_radius_m)
from ctsdr_shape.calibration import paper_calibration
from ctsdr_shape.trajectory import JTrajectory

CAL = paper_calibration()


def deployed(positions: np.ndarray, insertion_m: float) -> np.ndarray:
    """Gauges past the guide's exit (0.445 - q by default) up to the tip at 0.445."""
    return (positions >= 0.445 - insertion_m) & (positions <= 0.445)


@pytest.mark.parametrize('tube', ['R39', 'R50', 'R117', 'straight'])
def test_ideal_model_at_full_travel_recovers_the_tube_arc(tube):
    model = build_model(ModelConfig(ideal=True, tube_radius_m=tube_radius_m(tube)))
    strain, quality = model.measure(0.050)
    s = model.positions_m
    inside = deployed(s, 0.050) & (s > 0.395 + 1e-9)
    arc = JTrajectory(0.015, tube_radius_m(tube)).curvature_of_arc_per_m
    np.testing.assert_allclose(CAL.curvature_per_m(strain[inside]), arc, rtol=1e-9, atol=1e-12)
    assert np.all(strain[~deployed(s, 0.050)] == 0.0) and np.all(quality == 1.0)


def test_insertion_moves_the_exit_along_the_fiber_and_the_straight_run_is_the_guide():
    # The J's 15 mm straight run is the guide behind the exit: whatever the stage has
    # pushed out is the tube's arc, from the first millimetre on.
    model = build_model(ModelConfig(ideal=True))
    s = model.positions_m
    for insertion, bent_from in ((0.050, 0.395), (0.030, 0.415), (0.010, 0.435),
                                 (0.0, None), (-0.01, None), (0.08, 0.395)):
        kappa = model.curvature_per_m(insertion)
        bent = s[kappa != 0.0]
        if bent_from is None:
            assert bent.size == 0            # nothing out of the guide (or retracted)
        else:
            assert bent.min() == pytest.approx(bent_from, abs=0.65e-3)
            assert bent.max() <= 0.445 + 1e-9
            np.testing.assert_allclose(kappa[kappa != 0.0], 1.0 / 0.050, rtol=1e-12)


def test_sensitivity_loss_makes_the_reconstructed_radius_larger():
    model = build_model(ModelConfig(ideal=True))
    model = type(model)(layout=model.layout, trajectory=model.trajectory, calibration=CAL,
                        effects=Effects(sensitivity=0.8, transition_m=0, noise_ue=0,
                                        null_probability=0))
    strain = model.clean_strain_ue(0.050)
    s = model.positions_m
    arc = (s > 0.400) & (s < 0.444)
    radius = 1.0 / CAL.curvature_per_m(strain[arc])
    np.testing.assert_allclose(radius, 0.050 / 0.8, rtol=1e-9)


def test_transition_is_a_linear_ramp_not_a_step():
    cfg = ModelConfig(sensitivity=1.0, transition_m=0.0065, noise_ue=0.0, null_probability=0.0)
    model = build_model(cfg)
    strain = model.clean_strain_ue(0.045)
    rising = np.flatnonzero(np.diff(strain) > 1.0)
    steps = np.diff(strain)[rising]
    first_ramp = steps[:np.argmax(np.diff(rising) > 1) + 1] if np.any(np.diff(rising) > 1) \
        else steps
    assert first_ramp.size >= 9                       # ~10 gauges over 6.5 mm
    np.testing.assert_allclose(first_ramp, first_ramp[0], rtol=1e-9)   # constant slope


def test_noise_and_null_gauges():
    model = build_model(ModelConfig(noise_ue=3.0, null_probability=0.01, gauge_count=20000,
                                    transition_m=0.0))
    strain, quality = model.measure(0.0)
    nulls = np.isnan(strain)
    assert 100 < nulls.sum() < 300
    assert np.std(strain[~nulls]) == pytest.approx(3.0, rel=0.05)
    assert np.all(quality[nulls] == 0.0) and np.all(quality[~nulls] > 0.9)


def test_full_size_sensor_and_a_metadata_change():
    model = build_model(ModelConfig(gauge_count=25_800))
    source = ModelSource(model, channel=1, rate_hz=31.25, insertion_m=lambda t: 0.045)
    assert source.sensor.gauge_count == 25_800
    assert source.sensor.positions_m()[-1] == pytest.approx(25_799 * 0.65e-3)
    shorter = source.shortened(100)
    assert shorter.sensor.gauge_count == 25_700 and shorter.frame(0.0).strain_ue.size == 25_700
    assert source.frame(0.0).strain_ue.size == 25_800


def test_model_configuration_is_validated():
    with pytest.raises(InterrogatorError, match='gauge_count = 0'):
        FiberLayout(gauge_count=0)
    with pytest.raises(InterrogatorError, match='sensitivity'):
        Effects(sensitivity=0.0)
    with pytest.raises(InterrogatorError, match="tube 'R12'"):
        tube_radius_m('R12')
    assert tube_radius_m(0.0) == math.inf and tube_radius_m('R117') == 0.117
    with pytest.raises(InterrogatorError, match='kind@N|<kind>'):
        ScheduledFault.parse('explode@3')
    assert ScheduledFault.parse('garbage@7') == (Fault.GARBAGE, 7)


def test_scripted_profile_is_a_triangle():
    values = [scripted_insertion_m(t, full_m=0.045, period_s=4.0) for t in (0, 1, 2, 3, 4)]
    np.testing.assert_allclose(values, [0.0, 0.0225, 0.045, 0.0225, 0.0])


@pytest.mark.parametrize('rate_hz', [0.0, -31.25, math.inf, math.nan])
def test_the_mock_refuses_a_rate_it_cannot_pace(rate_hz):
    from ctsdr_interrogator.mock_odisi import MockOdisi

    source = ModelSource(build_model(ModelConfig(gauge_count=10)), channel=1, rate_hz=rate_hz,
                         insertion_m=lambda t: 0.0)
    with pytest.raises(InterrogatorError, match='rate_hz'):
        MockOdisi(source)


def _read_session(port: int, session, until, timeout_s: float = 20.0) -> list:
    """Connect, feed what arrives to `session` until `until(events)` holds, then hang up."""
    import socket
    import time

    events: list = []
    with socket.create_connection(('127.0.0.1', port), timeout=10) as sock:
        events += session.on_connect()
        deadline = time.monotonic() + timeout_s
        while not until(events) and time.monotonic() < deadline:
            data = sock.recv(1 << 16)
            if not data:
                break
            events += session.feed(data)
    events += session.on_disconnect()
    return events


def test_a_client_that_reconnects_finds_the_instrument_still_measuring():
    """Arm and Start are user actions, not per connection: after a drop the instrument
    acknowledges and streams on, its next periodic metadata says `measuring`."""
    from ctsdr_interrogator.mock_odisi import MockConfig, MockOdisi
    from ctsdr_interrogator.session import (LinkState, OdisiSession, StateEvent, StrainEvent,
                                            TareEvent)

    source = ModelSource(build_model(ModelConfig(gauge_count=50, ideal=True)), channel=1,
                         rate_hz=31.25, insertion_m=lambda t: 0.045)
    mock = MockOdisi(source, MockConfig(port=0, metadata_period_s=0.5)).start()
    session = OdisiSession()

    def strain_count(n):
        return lambda events: sum(isinstance(e, StrainEvent) for e in events) >= n
    try:
        first = _read_session(mock.port, session, strain_count(3))
        again = _read_session(mock.port, session, strain_count(3))
    finally:
        mock.stop()

    def states(events):
        return [e.state for e in events if isinstance(e, StateEvent)]

    assert states(first)[:4] == [LinkState.CONNECTED, LinkState.ACKNOWLEDGED,
                                 LinkState.STOPPED, LinkState.MEASURING]
    assert any(isinstance(e, TareEvent) for e in first)
    # second link: no Arm (no `stopped`, no tare); measuring again from the periodic metadata
    assert states(again)[:3] == [LinkState.CONNECTED, LinkState.ACKNOWLEDGED,
                                 LinkState.MEASURING]
    assert not any(isinstance(e, TareEvent) for e in again)
    # what came before that metadata was held, then published: nothing lost to the policy
    assert session.stats.released_from_hold > 0 and session.stats.drops['not_measuring'] == 0
