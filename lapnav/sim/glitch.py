"""Perturbations of a simulated flight ("glitches"), for tracking-failure and relocalization tests.

A glitch is ``KIND:START:LENGTH[:VALUE]`` over the frames START .. START+LENGTH-1:

* ``blackout``  : the view is blocked (lens wiped, scope against tissue): black images with sensor noise and no
                  ground-truth depth (NaN); the camera keeps moving along its path;
* ``blur``      : a blur burst: both images Gaussian-blurred with sigma VALUE px (default 4); depth unchanged;
* ``reinsert``  : the camera is pulled out and reinserted elsewhere: a blackout, after which the whole rest of the
                  path is shifted by VALUE mm (default 9) along the camera's x axis at the end of the blackout;
* ``foreign``   : frames of another scene (another tissue at the same pose), with that scene's depth.

``lapnav sim --glitch blackout:60:8 --glitch foreign:100:1`` (repeatable). Ground truth stays exact: the poses are
those of the (shifted) path, gt_depth is what the camera sees (NaN while blacked out).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

KINDS = ("blackout", "blur", "reinsert", "foreign")
DEFAULT_VALUE = {"blackout": 0.0, "blur": 4.0, "reinsert": 9.0, "foreign": 0.0}
FOREIGN_SEED_OFFSET = 7919  # the other scene: seed + this


@dataclass(frozen=True)
class Glitch:
    kind: str
    start: int
    length: int
    value: float = 0.0

    @property
    def end(self) -> int:
        """First frame after the glitch."""
        return self.start + self.length

    def covers(self, index: int) -> bool:
        return self.start <= index < self.end

    def __str__(self) -> str:
        v = f":{self.value:g}" if self.kind in ("blur", "reinsert") else ""
        return f"{self.kind}:{self.start}:{self.length}{v}"


def parse_glitch(spec) -> Glitch:
    """``Glitch`` from "KIND:START:LENGTH[:VALUE]" (or a Glitch); InputError with the reason when malformed."""
    if isinstance(spec, Glitch):
        g = spec
    else:
        parts = str(spec).strip().split(":")
        if len(parts) not in (3, 4) or parts[0] not in KINDS:
            raise InputError(
                f"sim: glitch {spec!r} is not KIND:START:LENGTH[:VALUE] with KIND one of {', '.join(KINDS)}"
            )
        try:
            start, length = int(parts[1]), int(parts[2])
            value = float(parts[3]) if len(parts) == 4 else DEFAULT_VALUE[parts[0]]
        except ValueError:
            raise InputError(f"sim: glitch {spec!r}: START and LENGTH must be integers, VALUE a number") from None
        g = Glitch(parts[0], start, length, value)
    if g.start < 0 or g.length < 1:
        raise InputError(f"sim: glitch {g}: START must be >= 0 and LENGTH >= 1")
    if g.kind == "blur" and not 0 < g.value <= 50:
        raise InputError(f"sim: glitch {g}: blur sigma must be within (0, 50] px")
    if g.kind == "reinsert" and not 0 <= g.value <= 100:
        raise InputError(f"sim: glitch {g}: reinsert offset must be within [0, 100] mm")
    return g


def parse_glitches(specs) -> tuple[Glitch, ...]:
    return tuple(parse_glitch(s) for s in (specs or ()))


def glitch_at(glitches, index: int) -> Glitch | None:
    """The first glitch covering frame ``index`` (None when the frame is clean)."""
    for g in glitches:
        if g.covers(index):
            return g
    return None


def apply_to_trajectory(poses: np.ndarray, glitches) -> np.ndarray:
    """The path with every ``reinsert`` applied: from its end on, shifted by VALUE mm along the camera x axis."""
    out = np.array(poses, dtype=float, copy=True)
    for g in glitches:
        if g.kind == "reinsert" and g.end < len(out):
            shift = out[g.end, :3, 0] * (g.value * 1e-3)
            out[g.end :, :3, 3] += shift
    return out
