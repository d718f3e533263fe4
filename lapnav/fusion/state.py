"""The per-frame tracker's state: everything ``Fusion.process`` carries from one frame to the next that is not the
map. Reset as one object (``TrackerState()``); ``forget_time`` drops what depends on the stamps."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .result import State

RECENT = 10  # tracked frames whose stamp gaps / texture figures make the running medians


@dataclass
class TrackerState:
    state: State = State.INITIALISING
    last_stamp: float | None = None  # stamp of the last frame processed (not skipped) since the map started
    last_tracked_stamp: float | None = None
    T_map_prev: np.ndarray | None = None  # pose of the last tracked frame (None: no map yet / not yet found)
    velocity: tuple[np.ndarray, float] | None = None  # (last relative motion, its stamp gap)
    prediction: list | None = None  # the model's vertex/normal pyramid at T_map_prev (odometry's reference)
    levels: list | None = None  # ... and the frame's own pyramid there
    dts: list[float] = field(default_factory=list)  # stamp gaps of the last tracked frames (s)
    nccs: list[float] = field(default_factory=list)  # model texture correlation of the last tracked frames
    sharps: list[float] = field(default_factory=list)  # ... and their texture contrast relative to the model's
    gap_frames: int = 0  # lost or depth-less frames since the last tracked one
    lost_frames: int = 0  # lost frames in a row (relocalization is throttled by it)
    finding: str = ""  # non-empty: the camera must be found in the map (load_map, rewind) first; why
    loaded: bool = False  # the map continues a saved one: never restarted as a young map
    reloc_failures: int = 0  # frames relocalization ran on and failed since the last tracked one (map segments)
    failing_since: float | None = None  # stamp of the first of them

    @property
    def initialised(self) -> bool:
        return self.T_map_prev is not None

    def tracked(self, T_map_cam: np.ndarray, stamp: float, state: State = State.TRACKING) -> None:
        """A frame was tracked at ``T_map_cam``: the gaps are closed."""
        self.T_map_prev = np.array(T_map_cam, dtype=float)
        self.last_tracked_stamp = float(stamp)
        self.gap_frames = self.lost_frames = 0
        self.reloc_failures, self.failing_since = 0, None
        self.state = state

    def reloc_failed(self, stamp: float) -> None:
        """Relocalization ran on a lost frame and did not find (or verify) the camera."""
        self.reloc_failures += 1
        if self.failing_since is None:
            self.failing_since = float(stamp)

    def lost(self, dt: float | None, max_gap: float) -> None:
        """Lost: the velocity is kept while the last tracked frame is at most a gap away (``dt``: its stamp gap),
        so that the next frame's prior still extrapolates the camera's motion over the whole gap (in a live
        graph that drops frames a lost frame means a larger step next time, not a stopped camera)."""
        self.state = State.LOST
        if dt is None or dt > max_gap:
            self.velocity = None
        self.gap_frames += 1
        self.lost_frames += 1

    def remember(self, dt: float | None, ncc: float, sharpness: float) -> None:
        """The running figures of a tracked frame: its stamp gap (None after a gap) and texture checks."""
        for values, x in ((self.dts, dt), (self.nccs, ncc), (self.sharps, sharpness)):
            if x is not None and np.isfinite(x):
                values.append(float(x))
                del values[:-RECENT]

    def forget_time(self) -> None:
        """The stamps went back: what depends on time goes (the map's pose and reference are kept)."""
        self.last_stamp = None
        self.velocity = None
        self.dts, self.nccs, self.sharps = [], [], []
