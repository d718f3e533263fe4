"""The map directory: what fusion writes and localization reads (written atomically, versioned).

Layout::

    MAP/manifest.json          {"format": "lapnav-map", "version": 1, "camera": StereoCamera dict (the input
                                camera_info the map was built from: size, K, D, R, P), "grid": {"width", "height",
                                "factor", "camera"} (the rectified grid it was fused at), "keyframe_size": [w, h],
                                "T_world_map": 4x4 | null, "keyframes": N, "surfels": M, ...}
    MAP/surfels.ply            binary PLY: x y z nx ny nz red green blue radius confidence timestamp
    MAP/keyframes/poses.txt    TUM lines: stamp tx ty tz qx qy qz qw (T_map_cam, left optical)
    MAP/keyframes/NNNNNN.png   rectified left images of the keyframes (same order as poses.txt), at the camera's
                               size or an integer decimation of it (lapnav.working_resolution.camera_for_size)
    MAP/keyframes/NNNNNN_mask.png  optional, mono8 255 = ignored (instruments, overlays when it was fused), the
                               keyframe image's size: localization takes no keypoint there
    MAP/<extra>/...            optional sub-directories other stages add (e.g. localization/)

``write_map`` builds the directory beside the target and renames it into place, so a reader (or a crash)
never sees a half-written map: the previous map stays whole until the new one is complete.

A map written before maps recorded their input camera has no "grid": its "camera" is the grid it was fused at
(``MapData.legacy_camera``), and readers accept images an integer multiple of its size as well.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from plyfile import PlyData, PlyElement, PlyParseError

from . import durable
from .camera import StereoCamera
from .errors import MapFormatError
from .geometry import T_to_pose, pose_to_T

MAP_FORMAT = "lapnav-map"
MAP_VERSION = 1

SURFEL_FIELDS = [
    ("x", "f4"),
    ("y", "f4"),
    ("z", "f4"),
    ("nx", "f4"),
    ("ny", "f4"),
    ("nz", "f4"),
    ("red", "u1"),
    ("green", "u1"),
    ("blue", "u1"),
    ("radius", "f4"),
    ("confidence", "f4"),
    ("timestamp", "f4"),
]


@contextmanager
def building_directory(path: str | os.PathLike, done: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Yield a new staging directory beside ``path``; when the block ends without error it replaces ``path``
    (lapnav.durable.replacing_dir: fsync, atomic swap, the previous version kept until the new one is in place,
    recovery after a crash at any step). On error ``path`` is left as it was. ``done(path)``: an existing
    ``path`` that is already complete (a concurrent builder got there first) is kept."""
    with durable.replacing_dir(path, done=done) as tmp:
        yield tmp


def _read_keyframe_mask(path: Path, shape) -> np.ndarray | None:
    """A keyframe's ignore mask (bool at ``shape``), None when the map has none for it."""
    if not path.is_file():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None or m.shape != tuple(shape):
        raise MapFormatError(f"{path} unreadable or not the keyframe image's size {shape[1]}x{shape[0]}")
    return m > 0


@dataclass
class Keyframe:
    stamp: float
    T_map_cam: np.ndarray  # 4x4
    image: np.ndarray  # rectified left image, HxW or HxWx3 uint8 (RGB)
    mask: np.ndarray | None = None  # HxW bool, the image's size: pixels ignored (instruments, overlays); None: none


@dataclass
class MapData:
    camera: StereoCamera
    positions: np.ndarray  # (M,3) float32, map frame, metres
    normals: np.ndarray  # (M,3) float32
    colors: np.ndarray  # (M,3) uint8 RGB
    radius: np.ndarray  # (M,) float32
    confidence: np.ndarray  # (M,) float32
    timestamp: np.ndarray  # (M,) float32 (frame index or seconds of last update)
    keyframes: list[Keyframe] = field(default_factory=list)
    T_world_map: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    grid: StereoCamera | None = None  # the (rectified) grid it was fused at; None: the camera's own size

    @property
    def num_surfels(self) -> int:
        return int(len(self.positions))

    @property
    def legacy_camera(self) -> bool:
        """Written before maps recorded their input camera: ``camera`` may be a decimated working grid."""
        return "format" in self.meta and "grid" not in self.meta


def _surfels_to_ply(m: MapData, path: Path) -> None:
    n = m.num_surfels
    arr = np.empty(n, dtype=SURFEL_FIELDS)
    for i, k in enumerate("xyz"):
        arr[k] = m.positions[:, i]
        arr["n" + k] = m.normals[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        arr[k] = m.colors[:, i]
    arr["radius"], arr["confidence"], arr["timestamp"] = m.radius, m.confidence, m.timestamp
    PlyData([PlyElement.describe(arr, "vertex")], text=False).write(str(path))


def write_map(
    path: str | os.PathLike,
    m: MapData,
    extra_dirs: dict[str, Path] | None = None,
    keep_subdirs: tuple[str, ...] = (),
    finalize: Callable[[Path], None] | None = None,
) -> Path:
    """Write ``m`` to directory ``path`` atomically. ``extra_dirs`` {name: src_dir} are copied in;
    ``keep_subdirs`` are carried over from an existing map at ``path``; ``finalize(staging_dir)`` runs on the
    complete staging copy before it is swapped in (lapnav.localization.map_finalizer builds the localization
    database there, so a published map is never written again: loading it never writes)."""
    path = Path(path).resolve()
    with building_directory(path) as tmp:
        _surfels_to_ply(m, tmp / "surfels.ply")
        kf = tmp / "keyframes"
        kf.mkdir()
        lines = []
        for i, k in enumerate(m.keyframes):
            img = k.image
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(kf / f"{i:06d}.png"), img):
                raise OSError(f"could not write keyframe image {i}")
            if k.mask is not None and np.any(k.mask):
                if not cv2.imwrite(str(kf / f"{i:06d}_mask.png"), np.where(k.mask, 255, 0).astype(np.uint8)):
                    raise OSError(f"could not write keyframe mask {i}")
            p, q = T_to_pose(k.T_map_cam)
            lines.append(f"{k.stamp:.9f} " + " ".join(f"{v:.9f}" for v in (*p, *q)))
        (kf / "poses.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        for name, src in (extra_dirs or {}).items():
            shutil.copytree(src, tmp / name)
        for name in keep_subdirs:
            if (path / name).is_dir() and not (tmp / name).exists():
                shutil.copytree(path / name, tmp / name)
        grid = m.grid if m.grid is not None else m.camera
        kf_size = [int(m.keyframes[0].image.shape[1]), int(m.keyframes[0].image.shape[0])] if m.keyframes else None
        manifest = {
            "format": MAP_FORMAT,
            "version": MAP_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "camera": m.camera.to_dict(),
            "grid": {
                "width": int(grid.width),
                "height": int(grid.height),
                "factor": max(1, int(m.camera.width) // max(1, int(grid.width))),
                "camera": grid.to_dict(),
            },
            "keyframe_size": kf_size,
            "surfels": m.num_surfels,
            "keyframes": len(m.keyframes),
            "T_world_map": None if m.T_world_map is None else np.asarray(m.T_world_map).tolist(),
        }
        # annotations (a read map's meta is its manifest): never the figures of what is written now
        manifest.update({k: v for k, v in m.meta.items() if k not in manifest})
        with open(tmp / "manifest.json", "w") as f:
            json.dump(manifest, f, indent=1)
        if finalize is not None:
            finalize(tmp)
    return path


def read_manifest(path: str | os.PathLike) -> dict:
    path = Path(path)
    mf = path / "manifest.json"
    if not mf.is_file():
        raise MapFormatError(f"{path}: not a lapnav map (no manifest.json)")
    try:
        manifest = json.loads(mf.read_text())
    except (OSError, ValueError) as e:
        raise MapFormatError(f"{mf}: unreadable manifest ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MAP_FORMAT:
        raise MapFormatError(
            f"{mf}: foreign map format {manifest.get('format') if isinstance(manifest, dict) else '?'!r}"
        )
    if manifest.get("version") != MAP_VERSION:
        raise MapFormatError(f"{mf}: map version {manifest.get('version')} unsupported (expected {MAP_VERSION})")
    return manifest


def read_map(path: str | os.PathLike, load_images: bool = True) -> MapData:
    """Load and validate a map directory; raises MapFormatError on anything corrupt. Never writes; consistent
    under a concurrent ``write_map`` (lapnav.durable.reading)."""
    with durable.reading(path) as p:
        return _read_map(p, load_images)


def _read_map(path: Path, load_images: bool) -> MapData:
    manifest = read_manifest(path)
    try:
        camera = StereoCamera.from_dict(manifest["camera"])
        ply = PlyData.read(str(path / "surfels.ply"))
        v = ply["vertex"].data
        positions = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float32)
        normals = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float32)
        colors = np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8)
        radius, conf, ts = (np.asarray(v[k], np.float32) for k in ("radius", "confidence", "timestamp"))
        if len(positions) != manifest.get("surfels", len(positions)):
            raise MapFormatError(
                f"{path}: surfels.ply holds {len(positions)} surfels, manifest says {manifest['surfels']}"
            )
        keyframes = []
        poses_txt = (path / "keyframes" / "poses.txt").read_text().split("\n")
        rows = [r.split() for r in poses_txt if r.strip() and not r.startswith("#")]
        if len(rows) != manifest.get("keyframes", len(rows)):
            raise MapFormatError(f"{path}: {len(rows)} keyframe poses, manifest says {manifest['keyframes']}")
        for i, r in enumerate(rows):
            vals = [float(x) for x in r]
            if len(vals) != 8:
                raise MapFormatError(f"{path}/keyframes/poses.txt line {i + 1}: expected 8 numbers")
            img = mask = None
            if load_images:
                img = cv2.imread(str(path / "keyframes" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise MapFormatError(f"{path}/keyframes/{i:06d}.png missing or unreadable")
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                mask = _read_keyframe_mask(path / "keyframes" / f"{i:06d}_mask.png", img.shape[:2])
            keyframes.append(Keyframe(vals[0], pose_to_T(vals[1:4], vals[4:8]), img, mask))
    except MapFormatError:
        raise
    except (OSError, KeyError, ValueError, TypeError, PlyParseError) as e:
        raise MapFormatError(f"{path}: corrupt map ({type(e).__name__}: {e})") from None
    T = manifest.get("T_world_map")
    grid = None
    if isinstance(manifest.get("grid"), dict) and "camera" in manifest["grid"]:
        try:
            grid = StereoCamera.from_dict(manifest["grid"]["camera"])
        except (KeyError, ValueError, TypeError) as e:
            raise MapFormatError(f"{path}: corrupt map (grid camera: {type(e).__name__}: {e})") from None
    return MapData(
        camera,
        positions,
        normals,
        colors,
        radius,
        conf,
        ts,
        keyframes,
        None if T is None else np.asarray(T, float),
        manifest,
        grid,
    )


def set_world_alignment(path: str | os.PathLike, T_world_map: np.ndarray | None, **extra) -> None:
    """Record the map->world alignment (and other manifest keys) in an existing map, atomically."""
    path = Path(path)
    manifest = read_manifest(path)
    manifest["T_world_map"] = None if T_world_map is None else np.asarray(T_world_map, float).tolist()
    manifest.update(extra)
    durable.write_text(path / "manifest.json", json.dumps(manifest, indent=1))


def archive_path(path: str | os.PathLike, label: str) -> Path:
    """A new sibling name for keeping a map that must not be overwritten: ``NAME-<label>-<YYYYmmddTHHMMSS>``
    (``-2``, ``-3``... when taken)."""
    path = Path(path)
    base = path.with_name(f"{path.name}-{label}-{time.strftime('%Y%m%dT%H%M%S')}")
    cand, i = base, 1
    while cand.exists():
        i += 1
        cand = base.with_name(f"{base.name}-{i}")
    return cand
