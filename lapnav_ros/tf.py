"""TF of a lapnav node: /tf (per pose, the sensor stamp) and /tf_static (latched: transient-local, all static
transforms in one message, republished whole when one changes, as tf2_ros.StaticTransformBroadcaster does)."""

from __future__ import annotations

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

import msg_adapters as ma

TF_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
TF_STATIC_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


def tf_available() -> str:
    """'' when tf2_msgs imports, else why not (scripts/setup.sh builds third_party/tf2_msgs)."""
    try:
        import tf2_msgs.msg  # noqa: F401

        return ""
    except ImportError as e:
        return f"tf2_msgs not importable ({e}); run scripts/setup.sh to build third_party/tf2_msgs"


class TfBroadcaster:
    """/tf and /tf_static publishers of ``node`` (absolute names: TF is global by convention)."""

    def __init__(self, node):
        from tf2_msgs.msg import TFMessage

        self.pub = node.create_publisher(TFMessage, "/tf", TF_QOS)
        self.pub_static = node.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
        self._static: dict[str, object] = {}

    def send(self, T: np.ndarray, stamp, parent: str, child: str) -> None:
        self.pub.publish(ma.make_tf_message([ma.matrix_to_transform_stamped(T, stamp, parent, child)]))

    def send_static(self, T: np.ndarray, stamp, parent: str, child: str) -> None:
        """Add (or replace) the static transform to ``child`` and republish all of them."""
        self._static[child] = ma.matrix_to_transform_stamped(T, stamp, parent, child)
        self.pub_static.publish(ma.make_tf_message(self._static.values()))
