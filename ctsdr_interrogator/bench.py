"""Decode benchmark: the decoders against each other, measured in the same run.

    python -m ctsdr_interrogator.bench [--repeat N]

For 70, 460 gauges (a 30 cm sensor) and 25,800 gauges (a 16.8 m ODiSI 6104 sensor
at 0.65 mm, ~285 KiB of JSON) it times, per measurement message and decoder (the
stdlib json and orjson through `decode_message(loads=...)`'s general path, and the
default: the simdjson fast path):
- the JSON parse alone (`loads`; the fast path has no separate parse);
- `decode_message`: parse, type and range checks, the Measurement record;
- the whole receive path: framer, CRC-16 check, decode and validation, strain
  frame, PointCloud2 build (`frame_to_msg`), i.e. what odisi_node does before
  publish. The budget is one frame at 31.25 Hz: 32 ms.
Messages come from the mock's sensing model (noise, null gauges, 2 decimals).
"""
from __future__ import annotations

import argparse
import json
import time
from typing import Callable

import orjson

from ctsdr_interrogator.mock_sources import ModelConfig, ModelSource, build_model
from ctsdr_interrogator.checksum import FrameFormat
from ctsdr_interrogator.encoding import (Instrument, dumps, measurement_document,
                                         metadata_document, values_for_json)
from ctsdr_interrogator.protocol import SystemStatus, decode_message
from ctsdr_interrogator.session import OdisiSession, SessionConfig, StrainEvent
from ctsdr_shape.health import summarize_ms
from ctsdr_shape.strain_msg import frame_to_msg

FRAME_BUDGET_MS = 1000.0 / 31.25
PARSERS: dict[str, Callable] = {'json (stdlib)': json.loads, 'orjson': orjson.loads}
FAST_PATH = 'simdjson fast path'
# decoder name -> `loads` for decode_message and the session; None = the default decoders
DECODERS: dict[str, Callable | None] = {**PARSERS, FAST_PATH: None}


def make_stream(gauges: int, count: int) -> tuple[bytes, list[bytes]]:
    """(metadata frame, measurement frames) for a sensor of `gauges` gauges."""
    model = build_model(ModelConfig(gauge_count=gauges))
    source = ModelSource(model, channel=1, rate_hz=31.25, insertion_m=lambda t: 0.045)
    fmt = FrameFormat()
    instrument = Instrument()
    meta = fmt.encode(dumps(metadata_document(status=SystemStatus.MEASURING,
                                              sensors=(source.sensor,), rate_hz=31.25,
                                              instrument=instrument)))
    frames = []
    for i in range(count):
        frame = source.frame(0.0)
        doc = measurement_document(sequence=i, stamp_ns=1_760_000_000_000_000_000 + i * 32_000_000,
                                   channel=1, data=values_for_json(frame.strain_ue, 2),
                                   quality=values_for_json(frame.quality, 3),
                                   instrument=instrument)
        frames.append(fmt.encode(dumps(doc)))
    return meta, frames


def _time_ms(fn: Callable[[bytes], object], items: list[bytes], repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        for item in items:
            started = time.perf_counter()
            fn(item)
            out.append((time.perf_counter() - started) * 1e3)
    return out


def _summary(times_ms: list[float]) -> tuple[float, float]:
    summary = summarize_ms(t * 1e-3 for t in times_ms)
    return summary.median_ms, summary.p95_ms


def measure(gauges: int, repeat: int, messages: int = 20) -> dict:
    """Parse, decode and receive-path median / p95 [ms] per decoder, for `main` and
    `ctsdr bench`. The decoders take turns on the same messages, once per repeat, so a
    load that comes and goes during the run weighs on each of them alike."""
    meta, frames = make_stream(gauges, messages)
    texts = [f[:f.rindex(b'\r\n')] for f in frames]
    result: dict = {'gauges': gauges, 'message_bytes': len(frames[0]),
                    'samples': len(frames) * repeat}
    sessions = {}
    for name, loads in DECODERS.items():
        session = OdisiSession(SessionConfig(loads=loads))
        session.on_connect()
        session.feed(meta)
        sessions[name] = session
    times: dict = {name: {'parse': [], 'decode': [], 'receive': []} for name in DECODERS}
    for _ in range(repeat):
        for name, loads in DECODERS.items():
            def decode_one(text: bytes, loads: Callable | None = loads) -> object:
                return decode_message(text, received_ns=0, loads=loads)

            def receive(frame: bytes, session: OdisiSession = sessions[name]) -> None:
                for event in session.feed(frame):
                    if isinstance(event, StrainEvent):
                        frame_to_msg(event.frame)

            if loads is not None:
                times[name]['parse'] += _time_ms(loads, texts, 1)
            times[name]['decode'] += _time_ms(decode_one, texts, 1)
            times[name]['receive'] += _time_ms(receive, frames, 1)
    for name, session in sessions.items():
        assert session.stats.dropped == 0
        figures: dict = {}
        for stage, values in times[name].items():
            if values:
                median, p95 = _summary(values)
                figures[f'{stage}_median_ms'], figures[f'{stage}_p95_ms'] = median, p95
        result[name] = figures
    return result


def bench(gauges: int, repeat: int) -> None:
    r = measure(gauges, repeat)
    print(f'\n{gauges} gauges: {r["message_bytes"] / 1024:.0f} KiB per message, '
          f'{r["samples"]} messages per figure')
    for name in DECODERS:
        m = r[name]
        parse = (f'parse {m["parse_median_ms"]:7.3f} ms (p95 {m["parse_p95_ms"]:7.3f})'
                 if 'parse_median_ms' in m else ' ' * 32)
        print(f'  {name:18s} {parse}   decode {m["decode_median_ms"]:7.3f} ms '
              f'(p95 {m["decode_p95_ms"]:7.3f})   receive path {m["receive_median_ms"]:7.3f} ms '
              f'(p95 {m["receive_p95_ms"]:7.3f})   '
              f'= {100 * m["receive_median_ms"] / FRAME_BUDGET_MS:4.1f} % of a 32 ms frame')
    std, orj, fast = r['json (stdlib)'], r['orjson'], r[FAST_PATH]
    print(f'  orjson vs stdlib: parse x{std["parse_median_ms"] / orj["parse_median_ms"]:.1f}; '
          f'fast path vs orjson: decode x{orj["decode_median_ms"] / fast["decode_median_ms"]:.1f}'
          f', receive path x{orj["receive_median_ms"] / fast["receive_median_ms"]:.1f}')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m ctsdr_interrogator.bench',
                                     description=__doc__.splitlines()[0])
    parser.add_argument('--repeat', type=int, default=5)
    args = parser.parse_args(argv)
    for gauges in (70, 460, 25_800):
        bench(gauges, args.repeat)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
