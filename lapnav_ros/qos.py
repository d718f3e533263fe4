"""The QoS profiles of the lapnav node graph (CONTRACT.md §2).

Images use sensor-data QoS: best effort, keep-last with a small depth, so a slow node drops old frames instead
of queueing them without bound. Everything else (camera_info, poses, paths, clouds, disparity) is reliable,
keep-last. ``qos_for_type`` picks one of the two for a message type name; ``adapted_subscription_qos``
chooses a subscription profile compatible with the publishers already on a topic (what a recorder needs).
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

SENSOR_DEPTH = 5  # frames kept per image topic: a slow consumer sees at most this many stale frames
RELIABLE_DEPTH = 10  # messages kept per reliable topic

SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=SENSOR_DEPTH,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
RELIABLE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=RELIABLE_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

# message types carried with sensor-data QoS (everything else is reliable)
SENSOR_TYPES = frozenset({"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"})


def is_sensor_type(msgtype: str) -> bool:
    """True for image types ('sensor_msgs/msg/Image' or the 'sensor_msgs/Image' spelling)."""
    pkg, _, name = msgtype.replace("/msg/", "/").partition("/")
    return f"{pkg}/msg/{name}" in SENSOR_TYPES


def qos_for_type(msgtype: str) -> QoSProfile:
    """SENSOR_QOS for images, RELIABLE_QOS for every other type."""
    return SENSOR_QOS if is_sensor_type(msgtype) else RELIABLE_QOS


def adapted_subscription_qos(publishers_info, depth: int = 100) -> QoSProfile:
    """A subscription profile that matches every given publisher (``node.get_publishers_info_by_topic``):
    reliable only when all publishers are reliable (a reliable reader does not match a best-effort writer),
    transient-local only when all are (to receive latched messages). ``depth`` is deep so that a recorder
    does not drop a burst."""
    infos = list(publishers_info)
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )
