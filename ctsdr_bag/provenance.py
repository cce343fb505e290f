"""Trial metadata that makes a bag self-describing: who, what tube, which calibration, which code.

Stored as metadata.yaml `custom_data` (string keys and values, as rosbag2 requires),
so `ros2 bag info` shows it and `ctsdr bag info` prints it. No ROS imports.
"""
from __future__ import annotations

import hashlib
import subprocess
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Mapping

from ctsdr_shape.calibration import PAPER_CALIBRATION_FILE

REPO_DIR = Path(__file__).resolve().parents[1]


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file, or a readable reason it has none."""
    try:
        digest = hashlib.sha256()
        with open(path, 'rb') as handle:
            for block in iter(lambda: handle.read(1 << 20), b''):
                digest.update(block)
        return digest.hexdigest()
    except OSError as exc:
        return f'unreadable: {exc.strerror or exc}'


def code_version() -> str:
    """`git describe` of the checkout this code runs from, else the installed version."""
    try:
        out = subprocess.run(['git', '-C', str(REPO_DIR), 'describe', '--always', '--dirty',
                              '--tags'], capture_output=True, text=True, timeout=5.0)
        if out.returncode == 0 and out.stdout.strip():
            return f'git {out.stdout.strip()}'
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        return f'ctsdr {importlib_metadata.version("ctsdr")}'
    except importlib_metadata.PackageNotFoundError:
        return 'unknown'


def trial_custom_data(*, trial_id: str, tube: str, protocol: str, calibration_file: str,
                      notes: str = '', extra: Mapping[str, str] = {}) -> dict[str, str]:
    """The custom_data keys every ctsdr bag carries (docs/bags.md, the trial metadata table)."""
    shipped = PAPER_CALIBRATION_FILE
    data = {
        'ctsdr.trial_id': trial_id,
        'ctsdr.tube': tube,
        'ctsdr.protocol': protocol,
        'ctsdr.calibration_file': calibration_file or "paper (shipped)",
        'ctsdr.calibration_sha256': file_sha256(calibration_file or shipped),
        'ctsdr.code_version': code_version(),
        'ctsdr.notes': notes,
    }
    data.update({str(k): str(v) for k, v in extra.items()})
    return data
