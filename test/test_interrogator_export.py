"""ODiSI export files: reader, writer, replay through the mock, and the bag round trip."""
from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctsdr_interrogator.errors import InterrogatorError
from ctsdr_interrogator.export_file import (default_header, parse_timestamp_ns, read_export,
                                            write_export)
from ctsdr_interrogator.mock_sources import ExportSource, sensor_from_export
from ctsdr_interrogator.mock_odisi import MockConfig, MockOdisi
from ctsdr_interrogator.session import OdisiSession, StrainEvent
from ctsdr_tools import cli
from ctsdr_tools.strain_bag import read_strain_bag
from interrogator_helpers import STAMP_NS

PERIOD_NS = 32_000_000


def sample(n_rows: int = 5, n_gauges: int = 12, seed: int = 0):
    rng = np.random.default_rng(seed)
    strain = np.round(rng.normal(0, 500, (n_rows, n_gauges)), 3)
    strain[1, 3] = np.nan
    strain[2, 0] = np.nan
    stamps = STAMP_NS // 1000 * 1000 + np.arange(n_rows) * PERIOD_NS
    return stamps, strain


def gages_file(tmp_path, n_rows=5, name='t_2025-10-09_08-53-20_ch1_gages.tsv', channel=1):
    stamps, strain = sample(n_rows)
    x = np.concatenate([[0.1, 0.25], 0.4 + np.arange(10) * 0.65e-3])
    names = ['g1', 'g2', *(f'tip[{i}]' for i in range(10))]
    path = write_export(tmp_path / name, header=default_header(channel=channel), x_m=x,
                        stamps_ns=stamps, strain_ue=strain, names=names,
                        tare_ue=np.arange(12) * 0.1)
    return path, x, stamps, strain


def test_gages_file_read_back(tmp_path):
    path, x, stamps, strain = gages_file(tmp_path)
    export = read_export(path)
    np.testing.assert_array_equal(export.x_m, x)
    np.testing.assert_array_equal(export.stamps_ns, stamps)
    np.testing.assert_array_equal(export.strain_ue, strain)
    np.testing.assert_allclose(export.tare_ue, np.arange(12) * 0.1)
    assert export.names[2] == 'tip[0]' and export.is_gages_file
    assert (export.channel, export.rate_hz, export.units) == (1, 31.25, 'microstrain')
    assert export.pitch_m == pytest.approx(0.65e-3) and export.warnings == ()


def test_full_file_keys_in_any_case_nan_cells_and_offsets(tmp_path):
    stamps, strain = sample(3, 6)
    header = {k.upper(): v for k, v in default_header(channel=2).items()}
    header['TIMEZONE'] = 'UTC-05:00'
    path = write_export(tmp_path / 'x_ch2_full.tsv', header=header, x_m=np.arange(6) * 0.00065,
                        stamps_ns=stamps, strain_ue=strain)
    text = path.read_text().replace('\t\t', '\tnan\t', 1)
    path.write_text(text)
    export = read_export(path)
    assert export.channel == 2 and not export.is_gages_file
    np.testing.assert_array_equal(export.strain_ue, strain)
    # the file's wall time is 5 h behind UTC
    np.testing.assert_array_equal(export.stamps_ns, stamps + 5 * 3600 * 10**9)


def test_reader_errors_and_warnings(tmp_path):
    bad = tmp_path / 'bad.tsv'
    bad.write_text('Channel:\t1\n')
    with pytest.raises(InterrogatorError, match='no line of dashes'):
        read_export(bad)
    bad.write_text('Channel:\t1\n-----\nTare\t\t\t1\n')
    with pytest.raises(InterrogatorError, match="no 'x-axis' row"):
        read_export(bad)
    bad.write_text('Timezone:\tPacific Standard Time\n-----\nx-axis\t\t\t0.1\n'
                   '2025-01-01 00:00:00\tmeasurement\tstrain\tabc\n')
    with pytest.raises(InterrogatorError, match=r'bad.tsv:4.*expected numbers'):
        read_export(bad)
    bad.write_text('-----\nx-axis\t\t\t0.1\n2025-01-01 00:00:00\tmeasurement\tstrain\t1e39\n')
    with pytest.raises(InterrogatorError, match=r'bad.tsv:3.*float32'):   # not a bag of inf
        read_export(bad)
    bad.write_text('Timezone:\tPacific Standard Time\n-----\nx-axis\t\t\t0.1\nwhat\t1\n')
    assert len(read_export(bad).warnings) == 2
    with pytest.raises(InterrogatorError, match='cannot read'):
        read_export(tmp_path / 'missing.tsv')


@settings(max_examples=100, deadline=None)
@given(st.integers(min_value=0, max_value=4_000_000_000 * 10**9))
def test_timestamp_format_round_trip(stamp_ns):
    from ctsdr_interrogator.export_file import format_timestamp
    micro_ns = stamp_ns // 1000 * 1000
    assert parse_timestamp_ns(format_timestamp(micro_ns)) == micro_ns
    assert parse_timestamp_ns('2025-10-09T08:53:20.5+02:00') == \
        parse_timestamp_ns('2025-10-09 06:53:20.500000')


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(st.lists(st.one_of(st.none(), st.floats(-1e5, 1e5, allow_nan=False)),
                         min_size=4, max_size=4), min_size=1, max_size=6))
def test_any_values_round_trip_through_a_file(tmp_path, rows):
    strain = np.array([[np.nan if v is None else v for v in row] for row in rows])
    stamps = STAMP_NS + np.arange(len(rows)) * PERIOD_NS
    path = write_export(tmp_path / 'h.tsv', header=default_header(), x_m=np.arange(4) * 0.001,
                        stamps_ns=stamps // 1000 * 1000, strain_ue=strain)
    np.testing.assert_array_equal(read_export(path).strain_ue, strain)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_import_round_trip_export_to_bag(tmp_path, storage, capsys):
    path, x, stamps, strain = gages_file(tmp_path)
    bag = tmp_path / 'bag'
    assert cli.main(['import-odisi', str(path), '-o', str(bag), '--storage', storage]) == 0
    assert 'wrote 5 strain messages' in capsys.readouterr().out
    messages = read_strain_bag(bag, 'strain')
    assert [t for t, _ in messages] == list(stamps)
    for (bag_time, frame), row in zip(messages, strain):
        assert frame.stamp_ns == bag_time and frame.frame_id == 'ctsdr_fiber'
        np.testing.assert_array_equal(frame.s_m, x.astype(np.float32))
        np.testing.assert_array_equal(frame.strain_ue, row.astype(np.float32))
    assert cli.main(['import-odisi', str(path), '-o', str(bag)]) == 1      # no overwrite
    assert 'exists' in capsys.readouterr().err


def test_import_two_channels_get_their_own_topics(tmp_path):
    first, *_ = gages_file(tmp_path, name='a_ch1_gages.tsv', channel=1)
    second, *_ = gages_file(tmp_path, n_rows=3, name='a_ch2_gages.tsv', channel=2)
    bag = tmp_path / 'bag2'
    assert cli.main(['import-odisi', str(first), str(second), '-o', str(bag)]) == 0
    assert len(read_strain_bag(bag, 'ch1/strain')) == 5
    frames = read_strain_bag(bag, 'ch2/strain')
    assert len(frames) == 3 and frames[0][1].frame_id == 'ctsdr_fiber_ch2'
    assert cli.main(['import-odisi', str(first), str(first), '-o', str(tmp_path / 'b3')]) == 1


def test_export_replayed_through_the_mock(tmp_path):
    path, x, stamps, strain = gages_file(tmp_path, n_rows=8)
    export = read_export(path)
    sensor = sensor_from_export(export)
    np.testing.assert_allclose(sensor.positions_m(), x)
    source = ExportSource(export, speed=8.0)
    mock = MockOdisi(source, MockConfig(port=0, decimals=None)).start()
    session = OdisiSession()
    got = []
    try:
        with socket.create_connection(('127.0.0.1', mock.port), timeout=10) as sock:
            session.on_connect()
            deadline = time.monotonic() + 20
            while len(got) < 8 and time.monotonic() < deadline:
                data = sock.recv(1 << 16)
                if not data:
                    break
                got += [e for e in session.feed(data) if isinstance(e, StrainEvent)]
    finally:
        mock.stop()
    assert [e.frame.stamp_ns for e in got] == list(stamps)
    for event, row in zip(got, strain):
        np.testing.assert_array_equal(event.frame.strain_ue, row)
        np.testing.assert_allclose(event.frame.s_m, x)


def test_gages_file_with_a_gage_beyond_the_segment_imports_in_increasing_s(tmp_path):
    """Gages come first in the file; the strain contract wants s increasing."""
    stamps, strain = sample(3, 5)
    x = np.array([0.9, 0.05, 0.4, 0.40065, 0.4013])
    path = write_export(tmp_path / 'o_ch1_gages.tsv', header=default_header(), x_m=x,
                        stamps_ns=stamps, strain_ue=strain,
                        names=['far', 'near', 'tip[0]', 'tip[1]', 'tip[2]'])
    bag = tmp_path / 'bag'
    assert cli.main(['import-odisi', str(path), '-o', str(bag)]) == 0
    order = [1, 2, 3, 4, 0]
    for (_, frame), row in zip(read_strain_bag(bag, 'strain'), strain):
        np.testing.assert_array_equal(frame.s_m, x[order].astype(np.float32))
        np.testing.assert_array_equal(frame.strain_ue, row[order].astype(np.float32))


def test_trailing_tabs_do_not_become_a_gauge_without_position(tmp_path):
    """A column with no x-axis value is not a gauge: it must not reach a frame as s = NaN."""
    path, x, stamps, strain = gages_file(tmp_path)
    lines = path.read_text().splitlines()
    body = lines.index('-' * 40) + 1
    path.write_text('\n'.join(lines[:body] + [line + '\t' for line in lines[body:]]) + '\n')
    export = read_export(path)
    np.testing.assert_array_equal(export.x_m, x)
    np.testing.assert_array_equal(export.strain_ue, strain)
    assert len(export.names) == x.size and export.tare_ue.size == x.size
    assert all(np.isfinite(frame.s_m).all() for frame in export.frames('f'))


def test_import_streams_the_file_instead_of_loading_it_whole(tmp_path, capsys):
    """Lab exports run to gigabytes: peak memory must stay near a row, not the file."""
    import tracemalloc

    n_rows, n_gauges = 200, 3000
    strain = np.round(np.random.default_rng(3).normal(0, 500, (n_rows, n_gauges)), 2)
    path = write_export(tmp_path / 'big_ch1_full.tsv', header=default_header(),
                        x_m=np.arange(n_gauges) * 0.65e-3,
                        stamps_ns=STAMP_NS // 1000 * 1000 + np.arange(n_rows) * PERIOD_NS,
                        strain_ue=strain)
    file_bytes = path.stat().st_size
    small, *_ = gages_file(tmp_path, n_rows=3)   # first-use imports and caches off the books
    assert cli.main(['import-odisi', str(small), '-o', str(tmp_path / 'warm')]) == 0
    tracemalloc.start()
    try:
        assert cli.main(['import-odisi', str(path), '-o', str(tmp_path / 'bag')]) == 0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert f'wrote {n_rows} strain messages' in capsys.readouterr().out
    assert peak < file_bytes / 2, (peak, file_bytes)    # whole-file reading needs > 2x
    frames = read_strain_bag(tmp_path / 'bag', 'strain')
    np.testing.assert_array_equal(frames[-1][1].strain_ue, strain[-1].astype(np.float32))


def test_a_bad_row_deep_in_the_file_leaves_no_half_bag(tmp_path, capsys):
    path, *_ = gages_file(tmp_path)
    lines = path.read_text().splitlines()
    lines[-2] = lines[-2].rsplit('\t', 1)[0] + '\tabc'
    path.write_text('\n'.join(lines) + '\n')
    bag = tmp_path / 'bag'
    assert cli.main(['import-odisi', str(path), '-o', str(bag)]) == 1
    err = capsys.readouterr().err
    assert f'{path.name}:{len(lines) - 1}' in err and 'no bag written' in err
    assert not bag.exists()


def test_a_row_dated_past_2038_leaves_no_half_bag(tmp_path, capsys):
    """ShapeError from deep in the stream (a stamp a ROS time cannot hold): one line, no bag."""
    stamps, strain = sample(6)
    stamps[4] = 4_102_444_800 * 10**9            # 2100-01-01
    path = write_export(tmp_path / 'late_ch1_full.tsv', header=default_header(),
                        x_m=np.arange(12) * 0.65e-3, stamps_ns=stamps, strain_ue=strain)
    bag = tmp_path / 'bag'
    assert cli.main(['import-odisi', str(path), '-o', str(bag)]) == 1
    err = capsys.readouterr().err
    assert 'import-odisi: ' in err and '2038' in err and 'no bag written' in err
    assert len(err.strip().splitlines()) == 1, err
    assert not bag.exists()


def test_an_unwritable_output_is_one_line_not_a_traceback(tmp_path, capsys):
    path, *_ = gages_file(tmp_path)
    blocker = tmp_path / 'not_a_dir'
    blocker.write_text('x')
    assert cli.main(['import-odisi', str(path), '-o', str(blocker / 'bag')]) == 1
    err = capsys.readouterr().err
    assert err.startswith('import-odisi: ') and 'no bag written' in err, err
    assert blocker.read_text() == 'x'
