"""The state x command table of docs/serial-protocol.md, read from the document, against the device.

The table is what a second implementer codes from, so it is parsed out of the markdown and
every cell is checked on `DeviceModel` (in process, simulated time: 144 cells in well under a
second). The firmware follows the model rule for rule (test_drive_agreement.py compares them
frame by frame), so a cell that drifts in the document, the model or the firmware fails here or
there. Cell words: `ok` (also `ok (no effect)`, `ok: IDLE ...`) or an error code number;
`ok in a stopped HOLD, else 15` is the one cell that depends on the state inside its column.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from ctsdr_drive import protocol as P
from ctsdr_drive.device_model import DeviceModel, Physical

DOC = Path(__file__).resolve().parents[1] / 'docs' / 'serial-protocol.md'
ARGS = {'WDT': (250,), 'JOYLOCK': (1,), 'DRILL': (100, 100), 'LIM': (0, 32000), 'HOME': (2000,),
        'MOVA': (100, 1000, 10000), 'MOVR': (100, 1000, 10000), 'JOG': (1000, 10000)}
COLUMNS = {'IDLE': ['IDLE'], 'MOVING JOG HOMING HOLD': ['MOVING', 'JOG', 'HOMING', 'HOLD'],
           'ALARM NOT_HOMED, HOMING_FAILED, MCU_WATCHDOG': ['ALARM_NOT_HOMED'],
           'ALARM COMM_WATCHDOG, HARD_LIMIT': ['ALARM_COMM_WATCHDOG'], 'ESTOP': ['ESTOP']}


def doc_table() -> dict[tuple[str, str], str]:
    """(state, command) -> 'ok' or the code, as the document's table says."""
    text = DOC.read_text()
    start = text.index('| command | IDLE |')
    rows = [ln for ln in text[start:].splitlines()[2:]]
    rows = rows[:next(i for i, ln in enumerate(rows) if not ln.startswith('|'))]
    header = [h.strip() for h in text[start:].splitlines()[0].strip('|').split('|')][1:]
    assert header == list(COLUMNS), header
    cells: dict[tuple[str, str], str] = {}
    for row in rows:
        commands, *values = [v.strip() for v in row.strip().strip('|').split('|')]
        for command in commands.strip('`').split():
            for column, value in zip(header, values):
                for state in COLUMNS[column]:
                    if value.startswith('ok in a stopped HOLD, else'):
                        cell = 'ok' if state == 'HOLD' else value.rsplit(' ', 1)[1]
                    else:
                        cell = re.match(r'ok|\d+', value).group(0)
                    cells[(state, command)] = cell
    return cells


class Device:
    """A DeviceModel driven by frames and simulated time."""

    def __init__(self) -> None:
        self.model = DeviceModel(physical=Physical())
        self.now = 0.0
        self.seq = 0
        self.lines: list[P.DeviceLine] = []
        self.send(P.encode_frame(0, 'HELLO'))

    def send(self, data: bytes) -> None:
        out = self.model.receive(data, self.now)
        self.lines += [P.parse_device_line(ln) for ln in out.split(b'\n') if ln]

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / 0.001)):
            self.now += 0.001
            self.model.advance(self.now, 0.001)

    def frame(self, command: str, *args: int) -> str:
        self.seq = P.next_seq(self.seq)
        self.lines.clear()
        self.send(P.encode_frame(self.seq, command, *args))
        reply = next(x for x in self.lines if isinstance(x, (P.Ack, P.Rejected)) and x.seq == self.seq)
        return 'ok' if isinstance(reply, P.Ack) else str(int(reply.code))


def in_state(state: str) -> Device:
    d = Device()
    if state == 'ALARM_NOT_HOMED':
        return d                                            # as it boots
    assert d.frame('ZERO') == 'ok' and d.frame('WDT', 5000) == 'ok'
    if state in ('MOVING', 'HOLD'):
        assert d.frame('MOVR', 20000, 1000, 10000) == 'ok'
    elif state == 'JOG':
        assert d.frame('JOG', 1000, 10000) == 'ok'
    elif state == 'HOMING':
        assert d.frame('HOME', 1000) == 'ok'
    elif state == 'ALARM_COMM_WATCHDOG':
        assert d.frame('WDT', 50) == 'ok' and d.frame('DRILL', 100, 100) == 'ok'
    elif state == 'ESTOP':
        d.send(bytes([P.OOB_ESTOP]))
    d.run(0.05)
    if state == 'HOLD':
        d.send(bytes([P.OOB_HOLD]))
        d.run(0.2)                                          # stopped, target kept
    elif state == 'ALARM_COMM_WATCHDOG':
        d.run(0.1)
    expect = state.split('_')[0]
    assert d.model.state.name == expect, (state, d.model.state)
    if expect == 'ALARM':
        assert d.model.alarm.name == state.split('_', 1)[1], d.model.alarm
    return d


TABLE = doc_table()


def test_the_document_table_has_every_command_in_every_state() -> None:
    commands = {c for _, c in TABLE}
    assert commands == {c.name for c in P.COMMANDS}
    assert len(TABLE) == 8 * len(commands)


@pytest.mark.parametrize('state', sorted({s for s, _ in TABLE}))
def test_each_state_answers_each_command_as_the_document_table_says(state: str) -> None:
    wrong = []
    for (s, command), expected in sorted(TABLE.items()):
        if s != state:
            continue
        got = in_state(state).frame(command, *ARGS.get(command, ()))
        if got != expected:
            wrong.append(f'{command}: device {got}, document {expected}')
    assert not wrong, wrong
