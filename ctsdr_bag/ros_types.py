"""The small ROS edge the recorder and player share: message classes by name, QoS both ways.

Only imported by the nodes (it imports rclpy). `Qos` (rosbags' record) is the form the
ROS-free core and metadata.yaml use; rclpy's QoSProfile is what a node needs.
"""
from __future__ import annotations

import importlib

from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)

from ctsdr_bag.errors import BagError

# Durations at or above this are "infinite" in rmw's sense; rclpy cannot take the
# 9223372036 s that rmw reports back, so they map to rclpy's "unset" (0 = default).
_INFINITE_NS = 9223372036 * 10**9


def message_class(msgtype: str):
    """'sensor_msgs/msg/PointCloud2' -> the generated Python class (BagError if unknown)."""
    try:
        package, kind, name = msgtype.split('/')
        return getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ValueError, ImportError, AttributeError):
        raise BagError(f'message type {msgtype!r} is not installed here; cannot publish or '
                       'subscribe to it') from None


def _time(ns: int) -> QosTime:
    sec, nsec = divmod(int(ns), 10**9)
    return QosTime(sec=sec, nsec=nsec)


def qos_from_rclpy(profile: QoSProfile) -> Qos:
    """rclpy's view of an offered profile -> the record metadata.yaml stores."""
    def enum(cls, value, default):
        try:
            return cls(int(value))
        except ValueError:
            return default
    return Qos(history=enum(QosHistory, profile.history, QosHistory.UNKNOWN),
               depth=int(profile.depth),
               reliability=enum(QosReliability, profile.reliability, QosReliability.UNKNOWN),
               durability=enum(QosDurability, profile.durability, QosDurability.UNKNOWN),
               deadline=_time(profile.deadline.nanoseconds),
               lifespan=_time(profile.lifespan.nanoseconds),
               liveliness=enum(QosLiveliness, profile.liveliness, QosLiveliness.UNKNOWN),
               liveliness_lease_duration=_time(profile.liveliness_lease_duration.nanoseconds),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def _duration(value: QosTime) -> Duration:
    ns = value.sec * 10**9 + value.nsec
    return Duration(nanoseconds=0 if ns >= _INFINITE_NS else ns)


def qos_to_rclpy(qos: Qos, *, depth_if_unknown: int) -> QoSProfile:
    """A stored profile -> a profile to offer again (what `ros2 bag play` does)."""
    history = (HistoryPolicy.KEEP_ALL if qos.history == QosHistory.KEEP_ALL
               else HistoryPolicy.KEEP_LAST)
    profile = QoSProfile(
        history=history, depth=qos.depth if qos.depth > 0 else depth_if_unknown,
        reliability=(ReliabilityPolicy.BEST_EFFORT if qos.reliability
                     == QosReliability.BEST_EFFORT else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if qos.durability
                    == QosDurability.TRANSIENT_LOCAL else DurabilityPolicy.VOLATILE),
        liveliness=(LivelinessPolicy.MANUAL_BY_TOPIC if qos.liveliness
                    == QosLiveliness.MANUAL_BY_TOPIC else LivelinessPolicy.AUTOMATIC))
    profile.deadline = _duration(qos.deadline)
    profile.lifespan = _duration(qos.lifespan)
    profile.liveliness_lease_duration = _duration(qos.liveliness_lease_duration)
    return profile


def subscription_qos(offered: list[Qos], depth: int) -> QoSProfile:
    """Subscribe so that every offered publisher matches, as `ros2 bag record` adapts.

    Reliable only if every publisher is reliable (a reliable reader never matches a
    best-effort writer); transient-local only if every publisher is, so latched state
    recorded after it was published still arrives.
    """
    reliable = bool(offered) and all(q.reliability == QosReliability.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == QosDurability.TRANSIENT_LOCAL
                                    for q in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def playback_qos(offered: list[Qos], override) -> QoSProfile:
    """Offer what the recorded publishers offered (all reliable -> reliable, all latched ->
    transient-local), then apply an override entry (`player.QosOverride`) if given.

    A bag without offered profiles (rosbags-written, e.g. `ctsdr import-odisi`) plays
    reliable and volatile, which every subscriber matches.
    """
    reliable = not offered or all(q.reliability != QosReliability.BEST_EFFORT for q in offered)
    latched = bool(offered) and all(q.durability == QosDurability.TRANSIENT_LOCAL
                                    for q in offered)
    depths = [q.depth for q in offered if q.depth > 0]
    depth = max(depths) if depths else (1 if latched else 100)
    profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=(ReliabilityPolicy.RELIABLE if reliable
                                      else ReliabilityPolicy.BEST_EFFORT),
                         durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                     else DurabilityPolicy.VOLATILE))
    if override is not None:
        if override.history is not None:
            profile.history = (HistoryPolicy.KEEP_ALL if override.history == 'keep_all'
                               else HistoryPolicy.KEEP_LAST)
        if override.depth is not None:
            profile.depth = override.depth
        if override.reliability is not None:
            profile.reliability = (ReliabilityPolicy.BEST_EFFORT
                                   if override.reliability == 'best_effort'
                                   else ReliabilityPolicy.RELIABLE)
        if override.durability is not None:
            profile.durability = (DurabilityPolicy.TRANSIENT_LOCAL
                                  if override.durability == 'transient_local'
                                  else DurabilityPolicy.VOLATILE)
    return profile
