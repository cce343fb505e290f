"""The strain frame: one interrogator measurement of one fiber, ROS-free.

This is the in-process form of the strain message contract (see
`ctsdr_shape.strain_msg` for the PointCloud2 form and docs/shape.md "Strain message"):
gauge positions `s_m` along the fiber in metres, strain in microstrain, the
interrogator's quality factor (NaN where unknown), invalid gauges as NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctsdr_shape.errors import ShapeError

NS_PER_S = 1_000_000_000
# builtin_interfaces/Time holds seconds as int32: the last stamp it can carry is
# 2038-01-19 03:14:07.999999999 UTC. Later (or negative) stamps would wrap silently.
STAMP_NS_MAX = (2**31 - 1) * NS_PER_S + NS_PER_S - 1


def split_stamp_ns(stamp_ns: int) -> tuple[int, int]:
    """Integer ns since the epoch -> (sec, nanosec) of a ROS time; ShapeError if it cannot hold it.

    The one place every writer of a ROS stamp (strain messages, paths, the mock's time
    fields) splits nanoseconds, so none of them can wrap past 2038 on its own.
    """
    value = int(stamp_ns)
    if not 0 <= value <= STAMP_NS_MAX:
        raise ShapeError(f'stamp {value} ns is outside what a ROS time holds (int32 seconds): '
                         f'expected 0..{STAMP_NS_MAX} (1970 to 2038-01-19 03:14:07 UTC)')
    return divmod(value, NS_PER_S)


def position_order(positions_m: np.ndarray) -> np.ndarray | None:
    """The stable order that sorts gauge positions, or None when they already increase.

    The strain contract wants s increasing, while ODiSI lists gages before segments
    wherever they lie: the decoder and the export reader both sort with this.
    """
    positions = np.asarray(positions_m)
    if positions.size < 2 or bool(np.all(np.diff(positions) > 0.0)):
        return None
    return np.argsort(positions, kind='stable')


@dataclass(frozen=True)
class StrainFrame:
    """One measurement. Arrays are float64, 1-D and of equal length.

    stamp_ns: acquisition time, nanoseconds since the Unix epoch (UTC).
    frame_id: names the fiber (e.g. 'ctsdr_fiber_ch1').
    s_m: gauge position along the fiber, metres, strictly increasing.
    strain_ue: strain in microstrain; NaN = invalid gauge.
    quality: quality factor per gauge; NaN = unknown.
    """

    stamp_ns: int
    frame_id: str
    s_m: np.ndarray
    strain_ue: np.ndarray
    quality: np.ndarray

    @classmethod
    def create(cls, *, stamp_ns: int, frame_id: str, s_m: np.ndarray, strain_ue: np.ndarray,
               quality: np.ndarray | None = None) -> 'StrainFrame':
        """Build a frame, converting to float64 and checking shapes."""
        s = np.asarray(s_m, dtype=np.float64).reshape(-1)
        e = np.asarray(strain_ue, dtype=np.float64).reshape(-1)
        q = (np.full(s.shape, np.nan) if quality is None
             else np.asarray(quality, dtype=np.float64).reshape(-1))
        if not (s.shape == e.shape == q.shape):
            raise ShapeError(
                f'strain frame arrays disagree in length: s_m {s.size}, strain_ue {e.size}, '
                f'quality {q.size}; expected equal lengths')
        split_stamp_ns(stamp_ns)   # raises ShapeError for a stamp a ROS time cannot hold
        return cls(int(stamp_ns), str(frame_id), s, e, q)

    @property
    def size(self) -> int:
        return int(self.s_m.size)
