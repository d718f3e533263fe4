"""Localization over every segment of a map directory (issue 30: map segments).

A fusion that stayed lost after the camera moved on to new tissue starts a new map segment (lapnav.fusion.segments)
and writes each segment it has not merged as a map directory of its own, ``MAP_DIR/segments/<k>/`` (segment 0 is
``MAP_DIR`` itself). A query may show any of them: it is tried in segment 0 first, then in the others in order,
and the first verified pose wins, in the frame of its segment (``lapnav.tf_frames.segment_frame``: ``map``,
``map_<k>``). Each segment's pose is verified as a single map's is, so a query of segment 1's tissue does not
get a pose in segment 0 unless segment 0 really shows it.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import LapnavError
from ..tf_frames import segment_frame
from .config import LocalizationConfig
from .descriptor import StudentDescriptor
from .localizer import Localizer, LocalizeResult

SEGMENTS_DIR = "segments"


def segment_dirs(map_dir) -> dict[int, Path]:
    """``{k: MAP_DIR/segments/<k>}`` for the segment directories there (k > 0), by k."""
    root = Path(map_dir) / SEGMENTS_DIR
    if not root.is_dir():
        return {}
    return {int(d.name): d for d in sorted(root.iterdir(), key=lambda d: d.name) if d.name.isdigit() and d.is_dir()}


class SegmentedLocalizer:
    """``localizers``: {segment: Localizer}, segment 0 the map directory itself."""

    def __init__(self, localizers: dict[int, Localizer]):
        if 0 not in localizers:
            raise ValueError("segment 0 (the map itself) is needed")
        self.localizers = dict(sorted(localizers.items()))

    @classmethod
    def load(
        cls, map_dir, cfg: LocalizationConfig | None = None, descriptor: StudentDescriptor | None = None, log=None
    ) -> SegmentedLocalizer:
        """The map (its errors raise, as ``Localizer.load``'s) and each readable segment directory; a segment that
        does not load is left out and ``log`` says why (the map goes on serving)."""
        cfg = cfg or LocalizationConfig()
        descriptor = descriptor or StudentDescriptor.load(cfg.descriptor_weights, cfg.device, cfg.retrieval_grid)
        locs = {0: Localizer.load(map_dir, cfg, descriptor, log=log)}
        for k, d in segment_dirs(map_dir).items():
            try:
                locs[k] = Localizer.load(d, cfg, descriptor, log=log)
            except (LapnavError, OSError) as e:
                if log is not None:
                    log(f"{d}: map segment {k} not loaded: {e}")
        return cls(locs)

    @property
    def db(self):
        """Segment 0's database (the map's)."""
        return self.localizers[0].db

    @property
    def num_frames(self) -> int:
        return sum(loc.db.num_frames for loc in self.localizers.values())

    def localize(self, image, camera=None, mask=None, base_frame: str = "map") -> tuple[LocalizeResult, str]:
        """(result, frame): the first verified pose over the segments (0 first), in its segment's frame; on failure
        segment 0's result, its message saying how many segments were searched."""
        first = None
        for k, loc in self.localizers.items():
            res = loc.localize(image, camera, mask=mask)
            if res.success:
                if k:
                    res.message = f"{res.message} (in map segment {k})".strip()
                return res, segment_frame(k, base_frame)
            first = first or res
        if len(self.localizers) > 1:
            first.message = f"{first.message} (searched {len(self.localizers)} map segments)"
        return first, base_frame
