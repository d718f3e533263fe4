"""The live viewer's parameters (viewer_node's ROS parameters, ``lapnav view``'s options): where the stream goes
and how much of the graph's output it shows."""

from __future__ import annotations

from dataclasses import dataclass

from lapnav.params import param, validate


@dataclass
class ViewerConfig:
    """What ``lapnav view`` / viewer_node streams to rerun, and where."""

    spawn: bool = param(False, "start a native rerun viewer and stream to it")
    connect: str = param("", "stream to a running rerun viewer or server at this URL (rerun+http://HOST:PORT/proxy)")
    web: bool = param(False, "serve the web viewer (gRPC on grpc_port, the page on web_port); prints the address")
    grpc_port: int = param(9876, "gRPC port of the web mode's rerun server", range=(1, 65535))
    web_port: int = param(9090, "HTTP port of the web viewer page", range=(1, 65535))
    save: str = param("", "also write everything shown to this .rrd file (written as it goes, closed at exit)")
    server_memory_limit: str = param(
        "512MiB", "web mode: what the gRPC server keeps for viewers that connect later (oldest dropped first)"
    )
    image_rate: float = param(5.0, "at most this many images (and depth layers) per second", unit="Hz", live=True)
    pose_rate: float = param(
        10.0,
        "at most this many camera frustum poses (and map-size samples) per second of stamp time; every pose joins "
        "the path, every tracking state change and new kind of verdict is logged",
        unit="Hz",
    )
    image_width: int = param(
        320, "images and depth layers decimated (integer factor) to at most this width, 0 = as received", unit="px"
    )
    jpeg_quality: int = param(
        0,
        "JPEG quality of the logged images, 0 = raw RGB (the default: the web viewer in headless Chromium showed JPEG "
        "images only as 'loading'; 75 makes a long --save ~10x smaller)",
        range=(0, 100),
    )
    map: bool = param(
        True,
        "subscribe to lapnav/surfels (fusion_node publishes its map, every surfels_period, only while someone does)",
    )
    map_period: float = param(
        1.0,
        "at least this long between logged surfel maps (fusion_node publishes one every surfels_period, 2 s)",
        unit="s",
        live=True,
    )
    max_map_points: int = param(150_000, "a larger map is logged as a random subset of this many surfels")
    path_period: float = param(1.0, "at least this long between logged camera paths", unit="s", live=True)
    nice: int = param(
        19,
        "added to every thread's niceness at start, and set on the autogroup of its session where it has a session "
        "of its own (lower CPU priority: where CPU is short the graph gets it first and the viewer drops frames), "
        "0 = unchanged",
        range=(0, 19),
    )
    stale_after: float = param(
        3.0,
        "no pose, depth or tracking verdict for this long: the state timeline shows 'no data' (graph down)",
        unit="s",
    )

    def __post_init__(self):
        validate(self)
        if (
            self.image_rate <= 0
            or self.pose_rate <= 0
            or self.map_period < 0
            or self.path_period < 0
            or self.stale_after <= 0
        ):
            raise ValueError("image_rate, pose_rate and stale_after must be > 0, map_period and path_period >= 0")
        if self.image_width < 0 or self.max_map_points < 1:
            raise ValueError("image_width must be >= 0 and max_map_points >= 1")

    def sinks(self) -> list[str]:
        """The outputs chosen, in words (empty: nowhere to stream)."""
        return [
            s
            for s, on in (
                ("spawn", self.spawn),
                (f"connect {self.connect}", self.connect),
                ("web", self.web),
                (f"save {self.save}", self.save),
            )
            if on
        ]
