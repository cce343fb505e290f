"""bag_recorder's memory over a long recording: what grows per chunk, and glibc's heap.

A 150 s soak (25,800 gauges at 31.25 Hz) grew bag_recorder's RSS by 22 MB: its heap kept
that much free space it never returned (glibc had moved the 310 KiB messages and the MCAP
chunk buffers into the heap, native_memory.py), and mcap's Writer kept a ~0.9 KiB
ChunkIndex object for each of the ~4-5 chunks a second. These tests pin both bounds by
counting objects and mappings, not by timing or RSS thresholds.
"""
from __future__ import annotations

import gc
import io
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from bag_helpers import POINTCLOUD2, read_topic, strain_bytes
from mcap.reader import make_reader
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from ctsdr_bag.layout import make_qos
from ctsdr_bag.writer import BagWriter, WriterOptions, _pack_chunk_indexes


def _live_chunk_indexes() -> int:
    gc.collect()
    return sum(isinstance(o, ChunkIndex) for o in gc.get_objects())


def test_chunk_indexes_are_not_kept_as_an_object_per_chunk(tmp_path: Path) -> None:
    now = [0.0]
    writer = BagWriter(tmp_path / 'b', options=WriterOptions(flush_period_s=0.2),
                       clock=lambda: now[0])
    writer.add_topic('/strain', POINTCLOUD2, [make_qos()])
    writer.add_topic('/tip', 'std_msgs/msg/String', [make_qos()])
    before = _live_chunk_indexes()
    frames = 2000
    for i in range(frames):                  # every frame 0.25 s later: one chunk each
        now[0] = i * 0.25
        writer.write('/strain', i, strain_bytes(10, i))
        writer.write('/tip', i, b'\x00\x01\x00\x00' + (1).to_bytes(4, 'little') + b'\x00')
    # mcap's own list held one ChunkIndex (with a dict) per chunk: ~2000 objects here
    assert _live_chunk_indexes() - before == 0
    packed = writer._file.chunk_indexes
    assert packed is not None and len(packed) >= frames - 1
    assert packed.nbytes / len(packed) < 200          # the serialized record, ~130 B
    writer.close()                           # finishes the last chunk too
    with open(writer.current_file, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == len(packed) == frames
    stamps = [t for t, _ in read_topic(tmp_path / 'b', '/strain')]
    assert stamps == list(range(frames))


@pytest.mark.parametrize('compression', [CompressionType.NONE, CompressionType.ZSTD])
def test_packed_chunk_indexes_write_the_same_file(compression: CompressionType) -> None:
    def write(pack: bool) -> bytes:
        out = io.BytesIO()
        mcap = Writer(out, chunk_size=4096, compression=compression)
        if pack:
            assert _pack_chunk_indexes(mcap) is not None
        mcap.start(profile='ros2', library='test')
        schema = mcap.register_schema('s', 'ros2msg', b'')
        channels = [mcap.register_channel(f'/t{c}', 'cdr', schema) for c in range(3)]
        for i in range(300):
            mcap.add_message(channels[i % 3], log_time=i, data=bytes(i % 97) * 7,
                             publish_time=i)
            if i % 17 == 0:
                mcap.flush()
        mcap.finish()
        return out.getvalue()

    assert write(pack=True) == write(pack=False)


@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='glibc malloc only')
@pytest.mark.parametrize('pinned', [False, True])
def test_large_buffers_stay_mapped_after_a_bigger_one_was_freed(pinned: bool) -> None:
    """glibc raises its mmap threshold to any freed mapped block, so a 310 KiB message then
    comes from the heap (and its hole stays there); pinned at start, it keeps its own mapping.

    glibc serves even a large block from a free heap block that fits, and what the interpreter
    left free in the heap differs from run to run (CI once had a free block over 310 KiB), so
    the block asked for is larger than all the heap's free space: then only the threshold
    decides."""
    script = textwrap.dedent(f'''
        import ctypes
        from ctsdr_bag.native_memory import keep_large_buffers_mapped
        libc = ctypes.CDLL('libc.so.6')
        class Info(ctypes.Structure):
            _fields_ = [(n, ctypes.c_size_t) for n in ('arena', 'ordblks', 'smblks',
                        'hblks', 'hblkhd', 'usmblks', 'fsmblks', 'uordblks', 'fordblks',
                        'keepcost')]
        libc.mallinfo2.restype = Info
        if {pinned}:
            assert keep_large_buffers_mapped()
        chunk = bytearray(8 << 20); del chunk    # a freed 8 MiB chunk buffer
        info = libc.mallinfo2()
        size = max(310 * 1024, info.fordblks + (256 << 10))
        assert size < 8 << 20, size     # under the raised threshold, so the test can fail
        message = bytearray(size)
        print(libc.mallinfo2().hblks - info.hblks)
    ''')
    out = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out == (['1'] if pinned else ['0'])


def test_the_recorder_node_pins_the_threshold_before_it_starts(monkeypatch) -> None:
    import ctsdr_bag.recorder_node as node
    calls: list[str] = []
    monkeypatch.setattr(node, 'keep_large_buffers_mapped', lambda: calls.append('pinned'))
    monkeypatch.setattr(node, 'run', lambda *a, **k: calls.append('run') or 0)
    assert node.main([]) == 0
    assert calls == ['pinned', 'run']
