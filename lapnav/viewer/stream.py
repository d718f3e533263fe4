"""What the live viewer logs to rerun, from arrays (ROS-free: viewer_node converts the messages and calls these).

Entity tree (the conventions of lapnav.viz's run.rrd; ``map`` = the reconstruction frame, camera RDF)::

    map                          ViewCoordinates RDF (static)
    map/camera                   Transform3D T_map_cam, each /lapnav/pose
    map/camera/left              Pinhole (rectified K at the logged image size)
    map/camera/left/image        the rectified left image (JPEG, decimated)
    map/camera/left/depth        DepthImage (uint16 mm, 0 = none) of the same stamp
    map/camera/left/confidence   Image L (confidence x 255) of the same stamp
    map/camera/left/instrument_mask  SegmentationImage (1 = instrument / overlay) of the same stamp
    map/camera/right             Transform3D T_left_right (from /tf_static)
    map/trajectory               the camera's path (its poses since the stamps last went back), a line strip
    map/surfels                  the surfel map (/lapnav/surfels): coloured points, radius = surfel radius
    map/localize                 /localize answers (a Transform3D + Pinhole, the latest; see log_localize)
    tracking                     StateChange: tracking / initialising / relocalized / lost / no data
    tracking/log                 TextLog: each new kind of verdict (status: reason) with its level
    tracking/surfels             Scalars: surfels in the map, per verdict
    diagnostics/<figure>/<node>  Scalars: processed_hz, latency_p50_ms, latency_max_ms (one plot per figure)
    diagnostics/input_hz/<node>/<topic>  Scalars: input rates
    diagnostics/drops/<node>/<kind>      Scalars: drop totals, once not zero
    diagnostics/state/<node>     TextLog: the node's state when it changes

Timelines: ``time`` (wall clock when the viewer received it: everything) and ``stamp`` (the messages' header
stamps: camera data, poses, map, verdicts; a timestamp for epoch stamps, a duration for a bag's own small stamps).

Throttling: one gate per camera stamp (``choose``): an image, its depth, confidence and mask are logged together or
not at all, at most ``image_rate`` per second; the map at most every ``map_period``, the path every
``path_period``; the camera frustum and the map size at most ``pose_rate`` per second of stamp time (every pose
still joins the path); tracking state and verdict changes always. The caller asks before converting a message
(``choose``, ``want_map``), so what is not shown costs only the look at its stamp. The path is drawn from the poses: a
/lapnav/path message holds every fused pose (thousands after a few minutes) and costs ~0.1 s to deserialise.
"""

from __future__ import annotations

import re
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from .config import ViewerConfig

_EST = (40, 120, 230)
MAX_PATH = 20_000  # positions kept for map/trajectory
_LEVELS = ("INFO", "WARN", "ERROR", "CRITICAL")
STATES = ("tracking", "initialising", "relocalized", "lost", "no data")
_STATE_COLORS = ((40, 200, 60), (230, 200, 40), (60, 160, 230), (220, 40, 40), (130, 130, 130))


def _transform(T) -> rr.Transform3D:
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def _kind(text: str) -> str:
    """A verdict without its figures ("lost: 12 correspondences" and "... 15 ..." are one kind)."""
    return re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "N", text)


class StampGate:
    """True at most ``rate`` times per second of stamp time (the camera's clock: a replay at any speed shows the
    same poses), with 10 % slack for jitter; True again at once when the stamps go back (another run)."""

    def __init__(self, rate: float):
        self.min_dt = 0.9 / float(rate) if rate > 0 else 0.0
        self._last = -np.inf

    def __call__(self, stamp: float) -> bool:
        if self._last <= stamp < self._last + self.min_dt:
            return False
        self._last = stamp
        return True


class RateGate:
    """True at most once per ``period`` seconds (``period`` 0: always)."""

    def __init__(self, period: float):
        self.period = float(period)
        self._last = -np.inf

    def __call__(self, now: float) -> bool:
        if now - self._last < self.period:
            return False
        self._last = now
        return True


def decimation(width: int, max_width: int) -> int:
    """The integer factor that brings ``width`` to at most ``max_width`` (0 = keep)."""
    return 1 if max_width <= 0 or width <= max_width else -(-int(width) // int(max_width))


def status_in_namespace(values: dict[str, str], ns: str) -> bool:
    """Whether a /diagnostics status (its key/values) is of a node in namespace ``ns`` ("" or "/" = any):
    /diagnostics is global, and the nodes of two namespaced graphs have the same names; their input topics
    (``received /cam1/stereo/depth``) say where they are."""
    ns = "/" + ns.strip("/") if ns.strip("/") else ""
    if not ns:
        return True
    topics = [k.split(" ", 1)[1] for k in values if k.startswith(("received ", "input_hz "))]
    return any(t == ns or t.startswith(ns + "/") for t in topics)


def blueprint():
    """The default layout: the map in 3D beside the camera's layers, the state timeline and the diagnostics."""
    import rerun.blueprint as rrb

    cam = "map/camera/left"
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="map",
                name="map",
                contents=["+ map/**", f"- {cam}/depth", f"- {cam}/confidence", f"- {cam}/instrument_mask"],
            ),
            rrb.Vertical(
                rrb.Spatial2DView(
                    origin=cam, name="camera (instrument mask)", contents=[f"+ {cam}/image", f"+ {cam}/instrument_mask"]
                ),
                rrb.Horizontal(
                    rrb.Spatial2DView(origin=cam, name="depth", contents=[f"+ {cam}/depth"]),
                    rrb.Spatial2DView(origin=cam, name="confidence", contents=[f"+ {cam}/confidence"]),
                ),
                rrb.StateTimelineView(origin="tracking", name="tracking state"),
                rrb.TextLogView(origin="tracking/log", name="tracking verdicts"),
                rrb.Tabs(
                    rrb.TimeSeriesView(
                        origin="diagnostics",
                        name="rates (Hz)",
                        contents=["+ diagnostics/processed_hz/**", "+ diagnostics/input_hz/**"],
                    ),
                    rrb.TimeSeriesView(
                        origin="diagnostics",
                        name="latency (ms)",
                        contents=["+ diagnostics/latency_p50_ms/**", "+ diagnostics/latency_max_ms/**"],
                    ),
                    rrb.TimeSeriesView(
                        origin="diagnostics", name="drops (totals)", contents=["+ diagnostics/drops/**"]
                    ),
                    rrb.TimeSeriesView(origin="tracking/surfels", name="map surfels"),
                ),
                row_shares=[4, 3, 2.5, 1.5, 3],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="time", state="collapsed"),
        collapse_panels=True,
    )


class LiveStream:
    """One live rerun recording fed from arrays. ``cfg`` says where it goes (``open``) and how much is shown;
    ``ns`` filters /diagnostics to one namespaced graph; ``clock``: wall-clock seconds (tests)."""

    def __init__(self, cfg: ViewerConfig, ns: str = "", app_id: str = "lapnav_live", clock=time.time):
        self.cfg, self.ns, self.clock = cfg, ns, clock
        self.rec = rr.RecordingStream(app_id)
        self._chosen: deque[int] = deque(maxlen=16)  # camera stamps (ns) whose layers are logged
        self._image_gate = RateGate(1.0 / cfg.image_rate)
        self._map_gate = RateGate(cfg.map_period)
        self._path_gate = RateGate(cfg.path_period)
        self._pose_gate = StampGate(cfg.pose_rate)
        self._size_gate = StampGate(cfg.pose_rate)
        self._traj: list[np.ndarray] = []  # camera positions of this run (map/trajectory)
        self._traj_stamp = -np.inf
        self._stamp_kind: str | None = None
        self._camera: tuple | None = None  # (K, width, height) of the camera_info last seen
        self._pinhole: tuple | None = None  # (K bytes, w, h) logged
        self._frames: dict[str, np.ndarray] = {}  # static transforms by child frame (T_parent_child), parent "map"
        self._state: str | None = None
        self._verdict: str | None = None
        self._node_state: dict[str, str] = {}
        self._series: set[str] = set()  # the diagnostics series logged so far
        self._last_data = None  # wall time of the last pose / depth / verdict
        self._rng = np.random.default_rng(0)
        self._last_map: tuple | None = None  # (stamp, points) of the map last logged
        self.counts: dict[str, int] = {}
        self.addresses: list[str] = []
        self._closed = False

    # ------------------------------------------------------------------ sinks
    def open(self) -> list[str]:
        """Attach the sinks of the config (spawn / connect / web / save); what to print: the addresses."""
        c = self.cfg
        if not c.sinks():
            raise ValueError("nowhere to stream: choose spawn, connect, web and/or save")
        sinks, out, web_uri = [], [], None
        if c.save:
            Path(c.save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(c.save)))
            out.append(f"recording to {c.save}")
        if c.spawn:
            rr.spawn(port=c.grpc_port, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{c.grpc_port}/proxy"))
            out.append(f"native viewer spawned (gRPC port {c.grpc_port})")
        if c.connect:
            sinks.append(rr.GrpcSink(c.connect))
            out.append(f"streaming to {c.connect}")
        if c.web:
            for port in (c.grpc_port, c.web_port):
                _check_port_free(port)  # rerun only logs a port it cannot bind, and serves nothing
            server = rr.GrpcServerSink(port=c.grpc_port, server_memory_limit=c.server_memory_limit, newest_first=True)
            web_uri = server.uri
            sinks.append(server)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        if web_uri is not None:
            rr.serve_web_viewer(web_port=c.web_port, open_browser=False, connect_to=web_uri)
            out.append(f"web viewer: {web_url(c.web_port, web_uri)}")
        self.rec.log("map", rr.ViewCoordinates.RDF, static=True)
        self.rec.log(
            "tracking",
            rr.StateConfiguration(values=list(STATES), labels=list(STATES), colors=list(_STATE_COLORS)),
            static=True,
        )
        self.rec.log(
            "map/camera/left/instrument_mask",
            rr.AnnotationContext([(0, "tissue", (0, 0, 0, 0)), (1, "instrument", (255, 40, 200))]),
            static=True,
        )
        self.addresses = out
        return out

    def close(self, timeout: float = 10.0) -> None:
        """Flush and detach every sink (idempotent): a saved .rrd is complete afterwards. The flush waits at most
        ``timeout`` s (a viewer that went away, a starved process: what is not written by then is not)."""
        if not self._closed:
            self._closed = True
            self.rec.flush(timeout_sec=timeout)
            self.rec.disconnect()

    # ------------------------------------------------------------------ time
    def _time(self, stamp: float | None = None) -> None:
        self.rec.reset_time()
        self.rec.set_time("time", timestamp=float(self.clock()))
        if stamp is not None:
            if self._stamp_kind is None:
                self._stamp_kind = "timestamp" if stamp > 1e8 else "duration"  # epoch time vs. a bag's own
            self.rec.set_time("stamp", **{self._stamp_kind: float(stamp)})

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _log(self, what: str, entity: str, *archetypes) -> None:
        for a in archetypes:
            self.rec.log(entity, a)
        self._count(what)

    # ------------------------------------------------------------------ gates (asked before converting)
    def choose(self, stamp_ns: int, now: float | None = None) -> bool:
        """Whether the camera layers (image, depth, confidence, mask) of this stamp are logged: the first of them
        to arrive decides, at most ``image_rate`` stamps per second."""
        if stamp_ns in self._chosen:
            return True
        if self._image_gate(time.monotonic() if now is None else now):
            self._chosen.append(stamp_ns)
            return True
        return False

    def want_map(self, now: float | None = None) -> bool:
        return self._map_gate(time.monotonic() if now is None else now)

    # ------------------------------------------------------------------ camera
    def camera(self, K, width: int, height: int) -> None:
        """The rectified left camera (K at width x height), from its camera_info."""
        self._camera = (np.asarray(K, np.float64).reshape(3, 3), int(width), int(height))

    def _layer_size(self, w: int, h: int) -> tuple[int, int, int]:
        k = decimation(w, self.cfg.image_width)
        return k, -(-w // k), -(-h // k)

    def _log_pinhole(self, w_in: int, h_in: int) -> None:
        """The pinhole of the logged layers: the camera's K scaled to the image size that came (image_rect may
        be decimated from the camera) and then to the logged size."""
        if self._camera is None:
            return
        K, cw, ch = self._camera
        k, w, h = self._layer_size(w_in, h_in)
        s = np.diag([w / cw, h / ch, 1.0])
        Ks = s @ K
        Ks[0, 2] = (K[0, 2] + 0.5) * w / cw - 0.5
        Ks[1, 2] = (K[1, 2] + 0.5) * h / ch - 0.5
        key = (Ks.round(6).tobytes(), w, h)
        if key != self._pinhole:
            self._pinhole = key
            self.rec.log(
                "map/camera/left",
                rr.Pinhole(
                    image_from_camera=Ks,
                    resolution=[w, h],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.01,
                ),
                static=True,
            )

    def _decimate(self, a: np.ndarray, area: bool) -> np.ndarray:
        k = decimation(a.shape[1], self.cfg.image_width)
        if k == 1:
            return a
        if area:
            w, h = -(-a.shape[1] // k), -(-a.shape[0] // k)
            return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
        return a[::k, ::k]

    def image(self, stamp: float, rgb: np.ndarray) -> None:
        """The rectified left image (H, W, 3) uint8 RGB or (H, W) mono."""
        self._time(stamp)
        self._log_pinhole(rgb.shape[1], rgb.shape[0])
        small = np.ascontiguousarray(self._decimate(rgb, area=True))
        q = self.cfg.jpeg_quality
        if q > 0:
            bgr = small if small.ndim == 2 else small[..., ::-1]
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
            if not ok:
                raise ValueError("image could not be JPEG-encoded")
            img = rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")
        else:
            img = rr.Image(small)
        self._log("image", "map/camera/left/image", img)

    def depth(self, stamp: float, depth_m: np.ndarray) -> None:
        """Depth (H, W) metres, NaN = none."""
        self._time(stamp)
        self._last_data = self.clock()
        self._log_pinhole(depth_m.shape[1], depth_m.shape[0])
        d = self._decimate(np.asarray(depth_m, np.float32), area=False)
        mm = np.where(np.isfinite(d) & (d > 0), np.clip(d * 1000.0, 0, 65535), 0).astype(np.uint16)
        self._log("depth", "map/camera/left/depth", rr.DepthImage(mm, meter=1000.0))

    def confidence(self, stamp: float, conf: np.ndarray) -> None:
        """Confidence (H, W) in [0, 1]."""
        self._time(stamp)
        c = self._decimate(np.asarray(conf, np.float32), area=False)
        u8 = (np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        self._log("confidence", "map/camera/left/confidence", rr.Image(u8, color_model="L"))

    def instrument_mask(self, stamp: float, mask: np.ndarray) -> None:
        """Instrument mask (H, W), nonzero = instrument."""
        self._time(stamp)
        m = (self._decimate(np.asarray(mask), area=False) > 0).astype(np.uint8)
        self._log(
            "instrument_mask", "map/camera/left/instrument_mask", rr.SegmentationImage(m, opacity=0.45, draw_order=10.0)
        )

    # ------------------------------------------------------------------ poses, frames, map
    def static_transform(self, parent: str, child: str, T) -> None:
        """A /tf_static transform: map -> map_N (segments) is kept for the poses in map_N; the left -> right camera
        is drawn as map/camera/right."""
        T = np.asarray(T, np.float64).reshape(4, 4)
        if parent == "map":
            self._frames[child] = T
        elif child.startswith("right") or child.endswith("right_camera_optical_frame"):
            self.rec.log("map/camera/right", _transform(T), static=True)

    def _in_map(self, T, frame_id: str):
        if frame_id in ("", "map"):
            return T
        T_map_frame = self._frames.get(frame_id)
        return None if T_map_frame is None else T_map_frame @ T

    def pose(self, stamp: float, T_frame_cam, frame_id: str = "map") -> bool:
        """A /lapnav/pose: T_frame_cam (4x4) in ``frame_id`` (map, or a segment map_N placed by /tf_static);
        False when its frame is not known (yet)."""
        T = self._in_map(np.asarray(T_frame_cam, np.float64).reshape(4, 4), frame_id)
        if T is None:
            return False
        self._last_data = self.clock()
        if self._pose_gate(stamp):
            self._time(stamp)
            self._log("pose", "map/camera", _transform(T))
        if self._traj and stamp < self._traj_stamp:  # the stamps went back: another run (a replay, a new camera)
            self._traj = []
        self._traj_stamp = stamp
        self._traj.append(T[:3, 3].astype(np.float32))
        if len(self._traj) > MAX_PATH:  # bounded: every other pose of the older half
            half = len(self._traj) // 2
            self._traj = self._traj[:half:2] + self._traj[half:]
        if len(self._traj) >= 2 and self._path_gate(time.monotonic()):
            self._time(stamp)
            self._log("path", "map/trajectory", rr.LineStrips3D([np.array(self._traj)], colors=[_EST], radii=[0.0002]))
        return True

    def surfels(self, stamp: float, xyz: np.ndarray, rgb: np.ndarray | None = None, radius=None) -> None:
        """The surfel map: (N, 3) positions in map, (N, 3) uint8 colours, (N,) radii (m)."""
        xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
        key = (float(stamp), len(xyz))
        if key == self._last_map:  # fusion_node republishes an unchanged map every surfels_period
            return
        self._last_map = key
        keep = np.all(np.isfinite(xyz), 1)
        n = int(keep.sum())
        if n > self.cfg.max_map_points:
            idx = np.flatnonzero(keep)
            keep = np.sort(self._rng.choice(idx, self.cfg.max_map_points, replace=False))
        pts = xyz[keep]
        col = None if rgb is None else np.asarray(rgb, np.uint8).reshape(-1, 3)[keep]
        rad = [0.0003] if radius is None else np.clip(np.asarray(radius, np.float32).reshape(-1)[keep], 1e-5, 0.005)
        self._time(stamp)
        self._log("surfels", "map/surfels", rr.Points3D(pts, colors=col, radii=rad))

    def localize(self, stamp: float, success: bool, T_map_cam=None, message: str = "") -> None:
        """A /localize answer: its pose as a frustum (map/localize) when it succeeded, a log line either way."""
        self._time(stamp)
        if success and T_map_cam is not None:
            self.rec.log("map/localize", _transform(T_map_cam))
        self._log(
            "localize",
            "tracking/log",
            rr.TextLog(f"/localize: {'ok' if success else 'failed'} {message}".strip(), level="INFO"),
        )

    # ------------------------------------------------------------------ state
    def tracking(self, stamp: float, level: int, message: str, state: str, surfels: float | None = None) -> None:
        """fusion_node's verdict on one depth frame (/lapnav/tracking): its state on the state timeline (when it
        changes), the verdict in the log (each new kind of verdict) and the map size."""
        self._last_data = self.clock()
        state = state if state in STATES else ("lost" if level >= 2 else str(state))
        kind = _kind(message)
        if state != self._state or kind != self._verdict:
            self._time(stamp)  # (the stamp is set only for what is logged: a frame's verdicts mostly are not)
        if state != self._state:
            self._state = state
            self.rec.log("tracking", rr.StateChange(state=state))
        if kind != self._verdict:
            self._verdict = kind
            self.rec.log("tracking/log", rr.TextLog(message, level=_LEVELS[min(max(int(level), 0), 3)]))
        if surfels is not None and np.isfinite(surfels) and self._size_gate(stamp):
            self._time(stamp)
            self.rec.log("tracking/surfels", rr.Scalars(float(surfels)))
        self._count("tracking")

    def diagnostics(self, statuses: dict[str, dict]) -> None:
        """One /diagnostics message ({name: {"level", "message", "values"}}, msg_adapters.diagnostics_to_dict):
        every figure as a scalar series per node, the node's state in its log when it changes. Statuses of nodes
        in another namespace are left out."""
        self._time(None)
        for name, st in statuses.items():
            v = st.get("values", {})
            if not status_in_namespace(v, self.ns):
                continue
            node = name.rsplit("/", 1)[-1].replace(":", "").replace(" ", "_") or "node"
            for key, val in v.items():
                if key.startswith("input_hz "):
                    ent = f"diagnostics/input_hz/{node}/{key.split(' ', 1)[1].strip('/').replace('/', '_')}"
                elif key in ("processed_hz", "latency_p50_ms", "latency_max_ms"):
                    ent = f"diagnostics/{key}/{node}"
                elif key.startswith("drops_") and (
                    val not in ("0", "0.0") or f"diagnostics/drops/{node}/{key[6:]}" in self._series
                ):
                    ent = f"diagnostics/drops/{node}/{key[6:]}"  # once not zero (a plot of zeros tells nothing)
                else:
                    continue
                try:
                    x = float(val)
                except ValueError:
                    continue
                if np.isfinite(x):
                    self._series.add(ent)
                    self.rec.log(ent, rr.Scalars(x))
            msg = str(st.get("message", ""))
            if _kind(msg) != self._node_state.get(node):
                self._node_state[node] = _kind(msg)
                self.rec.log(
                    f"diagnostics/state/{node}", rr.TextLog(msg, level=_LEVELS[min(max(int(st.get("level", 0)), 0), 3)])
                )
        self._count("diagnostics")

    def heartbeat(self) -> None:
        """Called about once a second: no pose, depth or verdict for ``stale_after`` s puts 'no data' on the state
        timeline (the graph stopped or restarts); the next verdict puts its state back."""
        if self._last_data is None or self._state == "no data":
            return
        if self.clock() - self._last_data > self.cfg.stale_after:
            self._time(None)
            self._state = "no data"
            self._verdict = None
            self.rec.log("tracking", rr.StateChange(state="no data"))
            why = f"no data from the graph for {self.cfg.stale_after:g} s"
            self.rec.log("tracking/log", rr.TextLog(why, level="WARN"))


def _check_port_free(port: int) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("0.0.0.0", int(port)))
        except OSError as e:
            raise OSError(f"port {port} is taken ({e.strerror}): choose another (--port / --grpc-port)") from None


def web_url(web_port: int, grpc_uri: str, host: str = "127.0.0.1") -> str:
    """The page to open for the web viewer at ``web_port`` showing the stream of ``grpc_uri``."""
    from urllib.parse import quote

    uri = grpc_uri.replace("0.0.0.0", host)
    return f"http://{host}:{web_port}/?url={quote(uri, safe='')}"
