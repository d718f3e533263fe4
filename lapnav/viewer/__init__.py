"""The live viewer's ROS-free core: what to log to rerun from the graph's arrays (lapnav_ros/nodes/viewer_node.py
converts the messages; ``lapnav view`` starts it)."""

from .config import ViewerConfig  # noqa: F401
from .stream import LiveStream, RateGate, StampGate, blueprint, decimation, status_in_namespace, web_url  # noqa: F401
