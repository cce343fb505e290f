"""A progress bar for long offline work: tqdm when it is installed, else a plain one on stderr."""
from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar('T')


def progress(items: Iterable[T], *, total: int | None, desc: str,
             enabled: bool = True) -> Iterator[T]:
    """Yield `items`, drawing progress on stderr when `enabled` and stderr is a terminal."""
    if not enabled or not sys.stderr.isatty():
        yield from items
        return
    try:
        from tqdm import tqdm
    except ImportError:
        yield from _plain(items, total=total, desc=desc)
        return
    yield from tqdm(items, total=total, desc=desc, unit='msg', file=sys.stderr)


def _plain(items: Iterable[T], *, total: int | None, desc: str) -> Iterator[T]:
    started = last = time.monotonic()
    done = 0
    for item in items:
        yield item
        done += 1
        now = time.monotonic()
        if now - last >= 0.5:
            last = now
            rate = done / max(now - started, 1e-9)
            share = f' {100.0 * done / total:5.1f} %' if total else ''
            sys.stderr.write(f'\r{desc}: {done}{"/" + str(total) if total else ""}{share} '
                             f'({rate:.0f}/s)')
            sys.stderr.flush()
    if done:
        sys.stderr.write(f'\r{desc}: {done} done in {time.monotonic() - started:.1f} s\n')
