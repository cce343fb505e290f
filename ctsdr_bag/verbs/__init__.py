"""`ctsdr` subcommands of ctsdr_bag, one module per verb (`add_arguments` + `run`), as ros2bag.

Each verb turns every BagError into one line on stderr and exit code 1; a traceback
from a bad bag is a bug.
"""
from __future__ import annotations

import sys
from typing import Callable

from ctsdr_bag.errors import BagError


def guarded(prog: str, body: Callable[[], int]) -> int:
    """Run `body`; a BagError becomes `prog: message` and exit code 1."""
    try:
        return int(body() or 0)
    except BagError as exc:
        print(f'{prog}: {exc}', file=sys.stderr)
        return 1
