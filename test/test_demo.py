"""The README's main job runs end to end and reports what the paper reports."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_demo_prints_table_and_writes_png(ros_env: dict[str, str], tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, '-m', 'ctsdr_tools.cli', 'demo', '--trials', '1', '--frames', '4',
         '--out', str(tmp_path)], env=ros_env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    rows = {m.group(1): (int(m.group(2)), float(m.group(3)), float(m.group(4)))
            for m in re.finditer(r'^(R\S+)\s+(\d+)\s+([\d.]+) \[.*?\]\s+([\d.]+) \[',
                                 result.stdout, re.MULTILINE)}
    assert set(rows) == {'R117', 'R50', 'R39', 'R-inf'}
    for label, (frames, tip_mm, shape_mm) in rows.items():
        assert frames == 4, label
        assert shape_mm <= tip_mm < 3.0, label  # same order as the paper's Table I
    # the tighter the bend, the larger the error from the sensitivity loss
    assert rows['R39'][1] > rows['R117'][1] > rows['R-inf'][1]
    png = tmp_path / 'shapes.png'
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
