"""The one exception type of ctsdr_bag: a bag that cannot be written, read or repaired."""
from __future__ import annotations


class BagError(RuntimeError):
    """What was wrong with which bag, said in one line a user can act on."""
