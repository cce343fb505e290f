"""Topic and frame names per channel, shared by odisi_node and the bag tools (no ROS)."""
from __future__ import annotations

from typing import Sequence


def channel_topic(base: str, channel: int, channels: Sequence[int]) -> str:
    """`strain` when one channel is configured, `ch<N>/strain` for several."""
    return base if len(channels) == 1 else f'ch{channel}/{base}'


def channel_frame_id(frame_id: str, channel: int, channels: Sequence[int]) -> str:
    """The frame id as given for one channel, `<frame_id>_ch<N>` for several."""
    return frame_id if len(channels) == 1 else f'{frame_id}_ch{channel}'
