"""Building the drive sketch and its simavr harness (firmware/sim), for bringup and tests.

`ctsdr bringup sim --firmware` runs the real sketch under simavr instead of sim_stage;
test/drive_backends.py builds the same way. Needs avr-gcc, arduino-mk, libsimavr-dev
(scripts/apt-packages.txt); `firmware_missing()` says what is absent.
"""
from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
FIRMWARE_DIR = REPO_ROOT / 'firmware' / 'ctsdr_drive'
HARNESS_SRC = REPO_ROOT / 'firmware' / 'sim' / 'ctsdr_fil.c'
SIMAVR_INCLUDE = Path('/usr/include/simavr')
ARDUINO_MK = Path('/usr/share/arduino/Arduino.mk')
ARDUINO_CORE = Path('/usr/share/arduino/hardware/arduino/avr/cores/arduino')


class FirmwareBuildError(RuntimeError):
    """The sketch or the simavr harness could not be built."""


def firmware_missing() -> str | None:
    """Why the firmware cannot be built and run here, or None."""
    missing = []
    for tool in ('avr-gcc', 'avr-g++', 'make', 'gcc'):
        if shutil.which(tool) is None:
            missing.append(tool)
    for path, pkg in ((ARDUINO_MK, 'arduino-mk'), (ARDUINO_CORE, 'arduino-core-avr'),
                      (SIMAVR_INCLUDE / 'sim_avr.h', 'libsimavr-dev')):
        if not path.exists():
            missing.append(f'{path} ({pkg})')
    if not FIRMWARE_DIR.is_dir():
        missing.append(f'{FIRMWARE_DIR} (a source checkout)')
    if missing:
        return ('firmware-in-the-loop needs ' + ', '.join(missing) +
                ': run scripts/bootstrap.sh --test as root, or apt-get install the packages in '
                'scripts/apt-packages.txt')
    return None


@dataclass(frozen=True)
class FirmwareBuild:
    elf: Path
    harness: Path

    def argv(self, port: str, start_steps: int = 2000) -> list[str]:
        """The harness command line: it links the sketch's UART pty at `port`, prints
        'pty NAME' and exits when its stdin closes (so it never outlives its parent)."""
        return [str(self.harness), str(self.elf), port, '--start-steps', str(start_steps)]


def build_firmware(out_dir: Path) -> FirmwareBuild:
    """Compile the sketch with arduino-mk and the simavr harness with gcc into `out_dir`.

    Incremental: make rebuilds only what changed, and a harness newer than its source is
    kept, so a second bringup (or test) with the same `out_dir` starts at once."""
    obj = out_dir / 'fw'
    result = subprocess.run(['make', '-s', '-C', str(FIRMWARE_DIR), f'OBJDIR={obj}'],
                            capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        raise FirmwareBuildError(f'firmware build failed:\n{result.stdout}\n{result.stderr}')
    elves = sorted(obj.glob('*.elf'))
    if not elves:
        raise FirmwareBuildError(f'firmware build left no ELF in {obj}')
    harness = out_dir / 'ctsdr_fil'
    if harness.exists() and harness.stat().st_mtime_ns >= HARNESS_SRC.stat().st_mtime_ns:
        return FirmwareBuild(elves[0], harness)
    result = subprocess.run(['gcc', '-O2', '-Wall', f'-I{SIMAVR_INCLUDE}', '-o', str(harness),
                             str(HARNESS_SRC), '-lsimavr', '-lutil', '-lpthread'],
                            capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        raise FirmwareBuildError(f'harness build failed:\n{result.stderr}')
    return FirmwareBuild(elves[0], harness)
