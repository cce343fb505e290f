"""The one exception type of ctsdr_interrogator (framing, decoding, export files, mock set-up)."""
from __future__ import annotations


class InterrogatorError(ValueError):
    """Bad ODiSI input or configuration; the message names the value and what was expected."""
