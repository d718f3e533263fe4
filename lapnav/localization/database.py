"""The localization database of a map directory (MAP/localization/): per map frame its pose, local keypoints
with descriptors and 3D map points, a global descriptor, and the frame-to-frame co-visibility.

Built from the map (paper Section II-D, "Map building"): the reconstructed surfels are projected into every
keyframe with a z-buffer visibility test; an image keypoint takes the depth of the visible map points that
project next to it, so every stored keypoint has a 3D point in ``map``. Stored as one npz + meta.json, written
atomically, versioned, and tied to the map it was built from and to the build parameters (a changed map or
changed parameters make it outdated, and ``Localizer.load`` rebuilds it).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..camera import StereoCamera
from ..errors import MapFormatError
from ..geometry import inv_T
from ..mapdir import building_directory, read_manifest, read_map
from ..working_resolution import camera_for_size
from .config import LocalizationConfig
from .covisibility import covisibility_matrix, voxel_ids
from .descriptor import StudentDescriptor
from .local_features import extractor_from_config, keypoint_mask
from .retrieval import rotated_views

DB_DIR = "localization"
DB_FORMAT = "lapnav-localization-db"
DB_VERSION = 4
BUILD_KEYS = (
    "retrieval_rotations",
    "features",
    "num_features",
    "feature_max_width",
    "mask_specular",
    "orb_scale_factor",
    "orb_levels",
    "zbuffer_cell_px",
    "depth_tolerance",
    "keypoint_search_px",
    "covis_voxel",
)
ARRAYS = ("poses", "kp_offsets", "kp_xy", "kp_xyz", "kp_desc", "covis", "global_desc", "frame_depth")


@dataclass
class LocalizationDatabase:
    camera: StereoCamera
    poses: np.ndarray  # (F,4,4) T_map_cam of the map frames
    kp_offsets: np.ndarray  # (F+1,) keypoints of frame i are [kp_offsets[i], kp_offsets[i+1])
    kp_xy: np.ndarray  # (K,2) float32 pixel coordinates
    kp_xyz: np.ndarray  # (K,3) float32 map points (map frame, metres)
    kp_desc: np.ndarray  # (K,D) local descriptors
    covis: np.ndarray  # (F,F) int32 co-observed voxels
    global_desc: np.ndarray  # (F,R,G) float32 global descriptors of each frame at R in-plane rotations
    frame_depth: np.ndarray  # (F,) float32 median depth (m) of the map points each frame sees
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.poses)

    def frame(self, i: int) -> slice:
        return slice(int(self.kp_offsets[i]), int(self.kp_offsets[i + 1]))


# ---------------------------------------------------------------- map -> observations
def visible_points(
    positions: np.ndarray,
    T_map_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    cell_px: int = 4,
    depth_tolerance: float = 0.05,
):
    """Indices of the map points visible in a camera (z-buffer on cells of ``cell_px``: a point is visible
    when its depth is within ``depth_tolerance`` (relative) of the nearest point of its cell), and their
    pixel coordinates (n,2) and depths (n,)."""
    T = inv_T(T_map_cam)
    pc = positions @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    idx = np.flatnonzero((z > 1e-6) & (u >= 0) & (u < width) & (v >= 0) & (v < height))
    u, v, z = u[idx], v[idx], z[idx]
    ncw = (width + cell_px - 1) // cell_px
    cid = (v // cell_px).astype(np.int64) * ncw + (u // cell_px).astype(np.int64)
    zmin = np.full(ncw * ((height + cell_px - 1) // cell_px), np.inf, np.float32)
    np.minimum.at(zmin, cid, z)
    vis = z <= zmin[cid] * (1 + depth_tolerance)
    return idx[vis], np.stack([u[vis], v[vis]], 1), z[vis]


def keypoint_points(
    kp_xy: np.ndarray, uv: np.ndarray, z: np.ndarray, K: np.ndarray, search_px: float, depth_tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame 3D points of keypoints from the visible map points projected within ``search_px`` (at
    least 1.5x their typical spacing) by inverse-distance weighted depth; keypoints on a depth discontinuity
    are dropped. Returns (ok mask, (n,3))."""
    if len(uv) < 1 or len(kp_xy) == 0:
        return np.zeros(len(kp_xy), bool), np.zeros((len(kp_xy), 3), np.float32)
    k = min(4, len(uv))
    tree = cKDTree(uv, balanced_tree=False, compact_nodes=False)  # the same neighbours, built 2-3x faster
    if len(uv) > 8:  # sparse maps: search at least 1.5x the typical spacing of the projected points
        sample = uv[:: max(1, len(uv) // 500)]
        spacing = float(np.median(tree.query(sample, k=2)[0][:, 1]))
        search_px = max(search_px, 1.5 * spacing)
    dist, nn = tree.query(kp_xy, k=k, distance_upper_bound=search_px)
    dist, nn = dist.reshape(len(kp_xy), k), nn.reshape(len(kp_xy), k)
    found = np.isfinite(dist)
    zz = np.where(found, z[np.minimum(nn, len(z) - 1)], np.nan)
    w = np.where(found, 1.0 / (dist + 0.25), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.nansum(zz * w, 1) / w.sum(1)
        spread = np.where(found, zz, -np.inf).max(1) - np.where(found, zz, np.inf).min(1)
    ok = (found.sum(1) >= min(2, k)) & np.isfinite(depth) & (spread <= depth_tolerance * depth)
    x = (kp_xy[:, 0] - K[0, 2]) / K[0, 0] * depth
    y = (kp_xy[:, 1] - K[1, 2]) / K[1, 1] * depth
    return ok, np.stack([x, y, depth], 1).astype(np.float32)


# ---------------------------------------------------------------- fingerprints
def map_fingerprint(map_dir: str | os.PathLike) -> str:
    """Hash of what the database depends on: manifest, keyframe poses and the surfel file."""
    p = Path(map_dir)
    h = hashlib.sha1()
    try:  # what the database is built from: not annotations added later (T_world_map, run metadata)
        mf = json.loads((p / "manifest.json").read_text())
        keys = {k: mf.get(k) for k in ("format", "version", "camera", "surfels", "keyframes")}
        keys.update({k: mf[k] for k in ("grid", "keyframe_size") if k in mf})  # maps that record their grid
        h.update(json.dumps(keys, sort_keys=True).encode())
    except (OSError, ValueError, AttributeError):
        h.update(b"missing")
    try:
        h.update((p / "keyframes/poses.txt").read_bytes())
    except OSError:
        h.update(b"missing")
    s = p / "surfels.ply"
    h.update(str(s.stat().st_size if s.exists() else -1).encode())
    with open(s, "rb") if s.exists() else open(os.devnull, "rb") as f:  # head + tail of the surfels
        h.update(f.read(1 << 16))
        if s.exists() and s.stat().st_size > (1 << 17):
            f.seek(-(1 << 16), os.SEEK_END)
            h.update(f.read())
    return h.hexdigest()[:20]


def build_signature(cfg: LocalizationConfig, descriptor_checksum: str) -> dict:
    return {**{k: getattr(cfg, k) for k in BUILD_KEYS}, "descriptor": descriptor_checksum}


# ---------------------------------------------------------------- build / load
def build_database(
    map_dir: str | os.PathLike,
    cfg: LocalizationConfig | None = None,
    descriptor: StudentDescriptor | None = None,
    progress=None,
    force: bool = False,
) -> Path:
    """Write ``map_dir/localization/`` (idempotent: an up-to-date database is kept unless ``force``). Maps are
    published with their database (``map_finalizer``); this is for a map directory one owns."""
    cfg = cfg or LocalizationConfig()
    map_dir = Path(map_dir)
    descriptor = descriptor or StudentDescriptor.load(cfg.descriptor_weights, cfg.device, cfg.retrieval_grid)
    out = map_dir / DB_DIR
    if not force and database_status(map_dir, cfg, descriptor.checksum) == "ok":
        return out
    arrays, meta = compute_database(map_dir, cfg, descriptor, progress)
    # a concurrent builder that got there first leaves a complete database: keep it
    with building_directory(out, done=lambda p: (p / "meta.json").is_file()) as tmp:
        _write_files(tmp, arrays, meta)
    return out


def map_finalizer(cfg: LocalizationConfig | None = None, descriptor: StudentDescriptor | None = None):
    """``write_map(..., finalize=map_finalizer(cfg))``: builds the database inside the map's staging copy, so the
    map is published whole with an up-to-date database and is never written again."""
    cfg = cfg or LocalizationConfig()
    descriptor = descriptor or StudentDescriptor.load(cfg.descriptor_weights, cfg.device, cfg.retrieval_grid)

    cache = ImageDescriptions()  # what the keyframe images give: the same keyframes on every autosave

    def finalize(stage: Path) -> None:
        arrays, meta = compute_database(stage, cfg, descriptor, cache=cache)
        (stage / DB_DIR).mkdir()
        _write_files(stage / DB_DIR, arrays, meta)

    return finalize


_FINALIZERS: dict[str, object] = {}


def publish_map(path: str | os.PathLike, m, cfg: LocalizationConfig | None = None, with_database: bool = True) -> Path:
    """Write map ``m`` to ``path`` atomically with its localization database built into the staging copy
    (``cfg``: the build parameters, default LocalizationConfig(); fusion_node passes params/localization.yaml's),
    so the published map is complete and loading it never writes. A map without keyframes is written without a
    database."""
    from ..mapdir import write_map

    finalize = None
    if with_database and m.keyframes:
        if cfg is None:
            cfg = LocalizationConfig()
        key = repr(cfg)
        if key not in _FINALIZERS:
            _FINALIZERS[key] = map_finalizer(cfg)
        finalize = _FINALIZERS[key]
    return write_map(path, m, finalize=finalize)


def _write_files(d: Path, arrays: dict, meta: dict) -> None:
    np.savez(d / "database.npz", **arrays)
    meta = {**meta, "npz_sha256": _sha256(d / "database.npz")}
    (d / "meta.json").write_text(json.dumps(meta, indent=1))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ImageDescriptions:
    """What a keyframe's image (and mask) alone gives the database, its local features and its global descriptors,
    kept between builds of the same map by one writer: fusion_node's autosave rebuilds the database of a map whose
    keyframes are mostly those of the last save, and the image part was 60 % of a build (70 keyframes: 3.4 of
    5.6 s). Keyed by a digest of the image, the mask and the build's settings, so an entry is exactly what would be
    computed again; holds the keyframes of the latest build only (bounded by the map's keyframes). Thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self._entries: dict[bytes, tuple] = {}

    @staticmethod
    def key(image: np.ndarray, mask: np.ndarray | None, settings: str) -> bytes:
        h = hashlib.blake2b(settings.encode(), digest_size=20)
        for a in (image, mask):
            if a is not None:
                a = np.ascontiguousarray(a)
                h.update(f"{a.shape}{a.dtype}".encode())
                h.update(a.data)
        return h.digest()

    def get(self, key: bytes):
        with self._lock:
            return self._entries.get(key)

    def keep(self, entries: dict[bytes, tuple]) -> None:
        """The latest build's entries replace the others."""
        with self._lock:
            self._entries = dict(entries)


def compute_database(
    map_dir: str | os.PathLike,
    cfg: LocalizationConfig,
    descriptor: StudentDescriptor,
    progress=None,
    cache: ImageDescriptions | None = None,
) -> tuple[dict, dict]:
    """(arrays, meta) of the database of ``map_dir`` (reads the map, writes nothing). ``cache``: the keyframe
    images' features and global descriptors of earlier builds (the result is the same with or without it)."""
    map_dir = Path(map_dir)
    fingerprint = map_fingerprint(map_dir)
    m = read_map(map_dir)
    cam = m.camera
    if not m.keyframes:
        raise MapFormatError(f"{map_dir}: the map has no keyframes to localize against")
    pos = np.ascontiguousarray(m.positions, np.float32)
    vox = voxel_ids(pos, cfg.covis_voxel)
    extractor = extractor_from_config(cfg)
    R = cfg.retrieval_rotations
    settings = repr((build_signature(cfg, descriptor.checksum), str(descriptor.device)))
    kept: dict[bytes, tuple] = {}
    offsets, xy_all, xyz_all, desc_all, visible, depth, gdesc = [0], [], [], [], [], [], []
    for i, kf in enumerate(m.keyframes):
        kh, kw = kf.image.shape[:2]
        kcam = camera_for_size(cam, kw, kh)  # keyframes: the camera's size or an integer decimation of it
        if kcam is None:
            raise MapFormatError(
                f"{map_dir}: keyframe {i} is {kw}x{kh}, neither the camera's {cam.width}x{cam.height} nor an integer "
                f"decimation of it"
            )
        K = kcam.K
        idx, uv, z = visible_points(pos, kf.T_map_cam, K, kw, kh, cfg.zbuffer_cell_px, cfg.depth_tolerance)
        visible.append(np.unique(vox[idx]))
        depth.append(float(np.median(z)) if len(z) else np.nan)
        key = ImageDescriptions.key(kf.image, kf.mask, settings)
        entry = cache.get(key) if cache is not None else None
        if entry is None:
            feats = extractor.extract(kf.image, keypoint_mask(kf.mask))  # none on instruments (a map fused with masks)
            entry = (feats, descriptor.describe(rotated_views(kf.image, R)))
        kept[key] = entry
        feats = entry[0]
        gdesc.append(entry[1])
        ok, pc = keypoint_points(feats.keypoints, uv, z, K, cfg.keypoint_search_px, cfg.depth_tolerance)
        T = kf.T_map_cam
        xy_all.append(feats.keypoints[ok])
        xyz_all.append((pc[ok] @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
        desc_all.append(feats.descriptors[ok])
        offsets.append(offsets[-1] + int(ok.sum()))
        if progress:
            progress(i + 1, len(m.keyframes))
    if cache is not None:
        cache.keep(kept)
    gdesc = np.concatenate(gdesc).reshape(len(m.keyframes), R, -1)
    depth = np.asarray(depth, np.float32)
    depth[~np.isfinite(depth)] = np.nanmedian(depth) if np.isfinite(depth).any() else 0.05
    arrays = {
        "poses": np.stack([kf.T_map_cam for kf in m.keyframes]).astype(np.float64),
        "kp_offsets": np.asarray(offsets, np.int64),
        "kp_xy": np.concatenate(xy_all).astype(np.float32),
        "kp_xyz": np.concatenate(xyz_all).astype(np.float32),
        "kp_desc": np.concatenate(desc_all),
        "covis": covisibility_matrix(visible, int(vox.max()) + 1 if len(vox) else 0),
        "global_desc": gdesc.astype(np.float32),
        "frame_depth": depth,
    }
    meta = {
        "format": DB_FORMAT,
        "version": DB_VERSION,
        "map_fingerprint": fingerprint,
        "build": build_signature(cfg, descriptor.checksum),
        "frames": len(m.keyframes),
        "keypoints": int(offsets[-1]),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "camera": cam.to_dict(),
        "legacy_camera": bool(m.legacy_camera),  # the camera may be a decimated grid (lapnav.mapdir)
    }
    return arrays, meta


def database_from_arrays(arrays: dict, meta: dict) -> LocalizationDatabase:
    """An in-memory database (``compute_database``'s output), validated like a loaded one."""
    return _validated(
        LocalizationDatabase(StereoCamera.from_dict(meta["camera"]), **arrays, meta=meta), meta, "(in memory)"
    )


def _read_meta(map_dir: Path) -> dict:
    mf = map_dir / DB_DIR / "meta.json"
    if not mf.is_file():
        raise FileNotFoundError(mf)
    try:
        meta = json.loads(mf.read_text())
    except (OSError, ValueError) as e:
        raise MapFormatError(f"{mf}: unreadable ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != DB_FORMAT:
        raise MapFormatError(f"{mf}: not a lapnav localization database")
    return meta


def database_status(map_dir: str | os.PathLike, cfg: LocalizationConfig, descriptor_checksum: str) -> str:
    """'ok', 'missing', 'outdated' (other version, other map, other parameters) or 'corrupt'."""
    map_dir = Path(map_dir)
    read_manifest(map_dir)  # the map itself must be valid (MapFormatError otherwise)
    try:
        meta = _read_meta(map_dir)
    except FileNotFoundError:
        return "missing"
    except MapFormatError:
        return "corrupt"
    if (
        meta.get("version") != DB_VERSION
        or meta.get("map_fingerprint") != map_fingerprint(map_dir)
        or meta.get("build") != build_signature(cfg, descriptor_checksum)
    ):
        return "outdated"
    return "ok" if (map_dir / DB_DIR / "database.npz").is_file() else "corrupt"


def load_database(map_dir: str | os.PathLike) -> LocalizationDatabase:
    """Read and validate ``map_dir/localization/``; MapFormatError when absent, foreign, of another version
    or inconsistent."""
    map_dir = Path(map_dir)
    try:
        meta = _read_meta(map_dir)
    except FileNotFoundError:
        raise MapFormatError(f"{map_dir}: no localization database (build it with build_database)") from None
    if meta.get("version") != DB_VERSION:
        raise MapFormatError(
            f"{map_dir / DB_DIR}: database version {meta.get('version')} unsupported (expected {DB_VERSION})"
        )
    npz = map_dir / DB_DIR / "database.npz"
    if not npz.is_file():
        raise MapFormatError(f"{npz}: missing (corrupt localization database)")
    if meta.get("npz_sha256") is not None and _sha256(npz) != meta["npz_sha256"]:
        raise MapFormatError(f"{npz}: checksum mismatch (corrupt localization database)")
    try:
        with np.load(npz, allow_pickle=False) as z:
            if not hasattr(z, "files"):
                raise ValueError("not an npz archive")
            arrays = {k: z[k] for k in ARRAYS}
    except (OSError, KeyError, ValueError, TypeError, EOFError) as e:
        why = "a required array is missing" if isinstance(e, KeyError) else "not a readable npz archive"
        raise MapFormatError(f"{npz}: corrupt localization database ({why})") from None
    except Exception as e:  # noqa: BLE001 - zipfile/zlib raise their own types on damaged members
        raise MapFormatError(f"{npz}: corrupt localization database ({type(e).__name__})") from None
    try:
        camera = StereoCamera.from_dict(meta["camera"])
    except (KeyError, ValueError, TypeError) as e:
        raise MapFormatError(f"{map_dir / DB_DIR}/meta.json: bad camera ({type(e).__name__}: {e})") from None
    return _validated(LocalizationDatabase(camera, **arrays, meta=meta), meta, map_dir / DB_DIR)


def _validated(db: LocalizationDatabase, meta: dict, where) -> LocalizationDatabase:
    F, K = db.num_frames, len(db.kp_xy)
    if not (
        db.poses.shape == (F, 4, 4)
        and db.kp_offsets.shape == (F + 1,)
        and db.kp_offsets[-1] == K
        and db.kp_xyz.shape == (K, 3)
        and len(db.kp_desc) == K
        and db.covis.shape == (F, F)
        and db.global_desc.ndim == 3
        and len(db.global_desc) == F
        and db.frame_depth.shape == (F,)
        and F == meta.get("frames")
    ):
        raise MapFormatError(f"{where}: inconsistent database arrays")
    return db
