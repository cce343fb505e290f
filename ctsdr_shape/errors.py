"""The one exception type of ctsdr_shape (calibration, reconstruction, strain contract)."""
from __future__ import annotations


class ShapeError(ValueError):
    """Bad calibration, bad strain input or an impossible reconstruction request.

    The message says what was wrong, with the offending value and what was expected.
    """
