"""The strain frame: one interrogator measurement of one fiber, ROS-free.

This is the in-process form of the strain message contract (see
`ctsdr_shape.strain_msg` for the PointCloud2 form and README "Strain message"):
gauge positions `s_m` along the fiber in metres, strain in microstrain, the
interrogator's quality factor (NaN where unknown), invalid gauges as NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctsdr_shape.errors import ShapeError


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
        if int(stamp_ns) < 0:
            raise ShapeError(f'strain frame stamp_ns {stamp_ns} is negative; expected >= 0')
        return cls(int(stamp_ns), str(frame_id), s, e, q)

    @property
    def size(self) -> int:
        return int(self.s_m.size)
