"""Relocalization against the map being built: a keyframe database that grows while mapping, queried only while
tracking is lost (or once after a gap) with the localization core of ``lapnav.localization``
(global descriptor -> top-N keyframes -> co-visibility clusters -> local features -> PnP RANSAC -> verification).

Unlike the map directory's database (``lapnav.localization.database``, built once from the saved surfels), this
one is filled incrementally and cheaply, one keyframe at a time:

* a keyframe is offered after every fused frame and kept when it is ``translation`` / ``rotation`` away from
  every kept one (sparser than the map's keyframes: insertion costs one local-feature extraction and one global
  descriptor; figures: docs/figures.md);
* its keypoints take their 3D points from the model's own prediction at that pose (the fused surfels' vertex
  map, camera frame -> map frame), not from a re-projection of the whole map;
* its global descriptor is computed at ONE roll; the query is described at ``retrieval_rotations`` rolls
  instead (the same minimum over relative rolls, paid only while lost);
* co-visibility counts shared ``covis_voxel`` voxels of the keyframes' vertex maps, updated incrementally
  through a voxel -> keyframes index (no rebuild).

With ``background`` (fusion's ``reloc_keyframes_background``, the default) an insertion's feature extraction and
descriptor run on one background thread, in the order offered, so that the frame that offered it is not held
up (inline, that frame's pose came late: docs/figures.md). Every read of the database (``localize``, ``len``,
the keyframe lists through ``flush``) first waits for the insertions in flight, and ``wants`` counts them, so the
database any query sees, and every result, is the same as with inline insertion.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..localization.config import LocalizationConfig
from ..localization.covisibility import cluster_frames
from ..localization.local_features import keypoint_mask, to_gray
from ..localization.matching import match_frames, single_thread_product, squared_norms
from ..localization.pnp import solve_pnp, verify_pose
from ..localization.retrieval import rotated_views
from .keyframes import near_any


@dataclass
class RelocResult:
    success: bool
    T_map_cam: np.ndarray | None
    message: str
    ms: float
    num_inliers: int = 0
    cluster: list = field(default_factory=list)


class KeyframeDatabase:
    """Keyframes (pose, local features with 3D map points, global descriptor, co-visibility) of the live map."""

    def __init__(
        self,
        K: np.ndarray,
        width: int,
        height: int,
        translation: float = 0.003,
        rotation: float = 0.09,
        max_keyframes: int = 0,
        loc_cfg: LocalizationConfig | None = None,
        descriptor=None,
        background: bool = False,
    ):
        self.K = np.asarray(K, float)
        self.width, self.height = int(width), int(height)
        self.translation, self.rotation = float(translation), float(rotation)
        self.max_keyframes = int(max_keyframes)
        self.cfg = loc_cfg or LocalizationConfig()
        self._descriptor = descriptor
        self._extractor = None
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="reloc-keyframes") if background else None
        self._in_flight: list[tuple[np.ndarray, Future]] = []  # (pose, insertion) offered, not yet waited for
        self._lock = threading.Lock()  # the keyframe lists, between the background insertion and ``wants``
        self.reset()
        self._add_ms: list[float] = []  # time of every insertion's work (ms; on the background thread there)

    # ------------------------------------------------------------ lazily loaded models
    @property
    def descriptor(self):
        if self._descriptor is None:
            from ..localization.descriptor import StudentDescriptor

            self._descriptor = StudentDescriptor.load(
                self.cfg.descriptor_weights, self.cfg.device, self.cfg.retrieval_grid
            )
        return self._descriptor

    @property
    def extractor(self):
        if self._extractor is None:
            from ..localization.local_features import extractor_from_config

            self._extractor = extractor_from_config(self.cfg)
        return self._extractor

    def reset(self) -> None:
        self.flush()  # an insertion offered before the reset lands before it, and is forgotten with the rest
        self.poses: list[np.ndarray] = []
        self.kp_xy: list[np.ndarray] = []
        self.kp_xyz: list[np.ndarray] = []
        self.kp_desc: list[np.ndarray] = []
        self.kp_sqnorm: list[np.ndarray] = []
        self.depth: list[float] = []
        self.gray: list[np.ndarray] = []  # uint8 grey image (the photometric reference of a verification)
        self.cloud: list[np.ndarray] = []  # (M,3) float64 its vertex map's every 8th pixel, map frame (co-visibility)
        self.ids: list[int] = []  # a stable id per keyframe (insertion count)
        self._gdesc = np.zeros((0, 0), np.float32)
        self._covis = np.zeros((0, 0), np.int32)
        self._voxels: dict[int, list[int]] = {}  # voxel key -> ids of the keyframes seeing it
        self._next_id = 0

    def __len__(self) -> int:
        self.flush()
        return len(self.poses)

    @property
    def background(self) -> bool:
        """Keyframes are inserted on a background thread (``offer`` only queues them)."""
        return self._executor is not None

    def global_descriptors(self) -> np.ndarray:
        """(N, D) the keyframes' global (retrieval) descriptors, in insertion order (a copy)."""
        self.flush()
        return self._gdesc[: len(self.poses)].copy()

    def covisibility(self) -> np.ndarray:
        """(N, N) int: 3D points (voxels) shared by each pair of keyframes, own count on the diagonal (a copy)."""
        self.flush()
        n = len(self.poses)
        return self._covis[:n, :n].copy()

    @property
    def add_ms(self) -> list[float]:
        """ms of every insertion so far (those in flight waited for)."""
        self.flush()
        return self._add_ms

    def flush(self) -> None:
        """Wait for the insertions in flight (re-raising an insertion's error here)."""
        while self._in_flight:
            _, fut = self._in_flight.pop(0)
            fut.result()

    def _reap(self) -> None:
        """Forget the insertions already done, in order (re-raising an insertion's error here)."""
        while self._in_flight and self._in_flight[0][1].done():
            self._in_flight.pop(0)[1].result()

    def set_background(self, on: bool) -> None:
        """Insert on a background thread from now on (``on``), or inline (the thread, if any, stopped: a map
        segment tracking has left keeps its keyframes without a thread)."""
        if on and self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="reloc-keyframes")
        elif not on:
            self.close()

    def close(self) -> None:
        """Finish the insertions in flight and stop the background thread."""
        self.flush()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    # ------------------------------------------------------------ insertion
    def wants(self, T_map_cam: np.ndarray) -> bool:
        """Whether a fused frame at this pose would join: no keyframe within ``translation`` and ``rotation`` of it
        (any keyframe, not only the last: a revisit adds none, the database grows with the area, not with time), the
        ones still being inserted included."""
        self._reap()
        with self._lock:
            poses = self.poses + [T for T, _ in self._in_flight]
        return not near_any(np.asarray(poses).reshape(-1, 4, 4), T_map_cam, self.translation, self.rotation)

    def offer(self, T_map_cam: np.ndarray, image: np.ndarray, vertex_cam: np.ndarray, mask=None) -> bool:
        """Add the frame when it moved enough since the last keyframe. ``vertex_cam`` (3,H,W) float32: the model's
        vertex map at this pose (camera frame, z = 0 where empty); ``mask`` (H,W) bool: pixels with no keypoint
        (instruments: their 3D point would be the tissue behind). Returns whether it was added (with
        ``background``: queued; the arrays are copied)."""
        if not self.wants(T_map_cam):
            return False
        T = np.array(T_map_cam, float)
        if self._executor is None:
            self._insert(T, image, vertex_cam, mask)
        else:
            m = None if mask is None else mask.copy()
            fut = self._executor.submit(self._insert, T, image.copy(), vertex_cam.copy(), m)
            self._in_flight.append((T, fut))
        return True

    def _insert(self, T: np.ndarray, image: np.ndarray, vertex_cam: np.ndarray, mask=None) -> None:
        t0 = time.perf_counter()
        feats = self.extractor.extract(image, keypoint_mask(mask))
        xy = feats.keypoints
        u = np.clip(np.rint(xy[:, 0]).astype(int), 0, self.width - 1)
        v = np.clip(np.rint(xy[:, 1]).astype(int), 0, self.height - 1)
        pc = vertex_cam[:, v, u].T.astype(np.float64)  # (K,3) camera frame
        ok = pc[:, 2] > 0
        xyz = (np.einsum("ij,kj->ik", pc[ok], T[:3, :3]) + T[:3, 3]).astype(np.float32)  # (no threaded BLAS)
        desc = feats.descriptors[ok]
        g = self.descriptor.describe_one(image).astype(np.float32)
        z = vertex_cam[2, ::8, ::8]
        sel = z > 0
        depth = float(np.median(z[sel])) if sel.any() else np.nan
        pts = np.einsum("ij,kj->ik", vertex_cam[:, ::8, ::8][:, sel].T.astype(np.float64), T[:3, :3]) + T[:3, 3]
        gray = to_gray(image)
        with self._lock:
            self._append(T, xy[ok].astype(np.float32), xyz, desc, g, depth, pts, gray)
            self._add_ms.append((time.perf_counter() - t0) * 1e3)

    def _voxel_keys(self, pts: np.ndarray) -> np.ndarray:
        q = np.floor(pts / self.cfg.covis_voxel).astype(np.int64) + (1 << 20)
        return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]

    def _append(self, T, xy, xyz, desc, g, depth, cloud, gray) -> None:
        keys = np.unique(self._voxel_keys(cloud))
        F = len(self.poses)
        if self._gdesc.shape[0] <= F:  # grow (capacity doubles)
            cap = max(16, 2 * self._gdesc.shape[0])
            gd = np.zeros((cap, g.shape[0]), np.float32)
            cv = np.zeros((cap, cap), np.int32)
            if F:
                gd[:F] = self._gdesc[:F]
                cv[:F, :F] = self._covis[:F, :F]
            self._gdesc, self._covis = gd, cv
        kid = self._next_id
        self._next_id += 1
        counts: Counter = Counter()
        for k in keys.tolist():
            lst = self._voxels.get(k)
            if lst is None:
                self._voxels[k] = [kid]
            else:
                counts.update(lst)
                lst.append(kid)
        pos = {i: j for j, i in enumerate(self.ids)}
        for other, c in counts.items():
            j = pos.get(other)
            if j is not None:
                self._covis[F, j] = self._covis[j, F] = c
        self._covis[F, F] = len(keys)
        self._gdesc[F] = g
        self.poses.append(T)
        self.kp_xy.append(xy)
        self.kp_xyz.append(xyz)
        self.kp_desc.append(desc)
        self.kp_sqnorm.append(squared_norms(desc) if len(desc) else np.zeros(0, np.float32))
        self.depth.append(depth)
        self.gray.append(gray)
        self.cloud.append(cloud)
        self.ids.append(kid)
        if self.max_keyframes > 0 and len(self.poses) > self.max_keyframes:
            self._drop_oldest()

    def _drop_oldest(self) -> None:
        for name in ("poses", "kp_xy", "kp_xyz", "kp_desc", "kp_sqnorm", "depth", "gray", "cloud", "ids"):
            del getattr(self, name)[0]
        F = len(self.poses)
        self._gdesc[:F] = self._gdesc[1 : F + 1]
        self._covis[:F, :F] = self._covis[1 : F + 1, 1 : F + 1]
        self._covis[F, :] = 0
        self._covis[:, F] = 0
        # the dropped id stays in the voxel index: unknown ids are ignored when counting

    # ------------------------------------------------------------ map segments (lapnav.fusion.segments)
    def _records(self) -> list[tuple]:
        """Every keyframe as the arguments of ``_append`` (after ``flush``)."""
        F = len(self.poses)
        return [
            (self.poses[i], self.kp_xy[i], self.kp_xyz[i], self.kp_desc[i], self._gdesc[i].copy(), self.depth[i],
             self.cloud[i], self.gray[i])
            for i in range(F)
        ]  # fmt: skip

    def _reload(self, records: list[tuple]) -> None:
        """The database made of ``records`` (``_records``' tuples), co-visibility recounted."""
        with self._lock:
            self.poses, self.kp_xy, self.kp_xyz, self.kp_desc, self.kp_sqnorm = [], [], [], [], []
            self.depth, self.gray, self.cloud, self.ids = [], [], [], []
            self._gdesc = np.zeros((0, 0), np.float32)
            self._covis = np.zeros((0, 0), np.int32)
            self._voxels, self._next_id = {}, 0
            for r in records:
                self._append(*r)

    def transform(self, T: np.ndarray) -> None:
        """Move every keyframe (pose, 3D points, co-visibility cloud) by the rigid transform ``T``: the database
        in another segment's frame."""
        self.flush()
        T = np.asarray(T, np.float64)
        R, t = T[:3, :3], T[:3, 3]

        def move(p):
            return np.einsum("ij,kj->ik", np.asarray(p, np.float64), R) + t

        recs = [
            (T @ P, xy, move(xyz).astype(np.float32), d, g, z, move(c), gr)
            for P, xy, xyz, d, g, z, c, gr in self._records()
        ]
        self._reload(recs)

    def absorb(self, other: KeyframeDatabase) -> None:
        """The keyframes of ``other`` (in this database's frame already) join this one, before its own (they are
        older: the first dropped with ``max_keyframes``)."""
        self.flush()
        other.flush()
        self._reload(other._records() + self._records())

    # ------------------------------------------------------------ query
    def localize(self, image: np.ndarray, K: np.ndarray | None = None, mask=None) -> RelocResult:
        """Pose of ``image`` (rectified left, the map camera) in the map, verified as ``Localizer`` verifies it
        (inliers, inlier ratio, reprojection RMS, pose uncertainty, consistency with the cluster's keyframes)."""
        t0 = time.perf_counter()
        self.flush()
        cfg = self.cfg
        F = len(self.poses)
        K = self.K if K is None else np.asarray(K, float)

        def fail(msg, n=0, cluster=()):
            return RelocResult(False, None, msg, (time.perf_counter() - t0) * 1e3, n, list(cluster))

        if F == 0:
            return fail("no keyframes yet")
        q = self.descriptor.describe(rotated_views(image, cfg.retrieval_rotations)).astype(np.float32)  # (R,D)
        db = self._gdesc[:F]
        d2 = (
            np.einsum("ij,ij->i", db, db)[:, None]
            - 2 * single_thread_product(db, q)
            + np.einsum("ij,ij->i", q, q)[None]
        ).min(1)
        n = min(cfg.retrieval_n, F)
        retrieved = np.argsort(d2, kind="stable")[:n]
        clusters = cluster_frames(retrieved, self._covis[:F, :F], cfg.covis_min_shared)
        feats = self.extractor.extract(image, keypoint_mask(mask))  # no keypoint on an instrument
        if len(feats) < cfg.min_inliers:
            return fail(f"only {len(feats)} keypoints in the image")
        depth = np.asarray(self.depth, np.float32)
        depth = np.where(np.isfinite(depth), depth, np.nanmedian(depth) if np.isfinite(depth).any() else 0.05)
        reasons, best_n, best_c = [], 0, []
        for ci, cluster in enumerate(clusters[: cfg.max_clusters]):
            qi, xyz = self._correspondences(feats.descriptors, cluster)
            res = solve_pnp(
                xyz, feats.keypoints[qi], K, cfg.pnp_reprojection_px, cfg.pnp_iterations, cfg.pnp_confidence
            )
            why = verify_pose(
                res,
                np.stack([self.poses[i] for i in cluster]),
                cfg.min_inliers,
                cfg.min_inlier_ratio,
                cfg.max_reprojection_px,
                cfg.max_pose_distance * depth[cluster],
                cfg.max_pose_angle_deg,
                cfg.max_position_std,
                cfg.max_rotation_std_deg,
            )
            if res.num_inliers > best_n:
                best_n, best_c = res.num_inliers, cluster
            if not why:
                return RelocResult(
                    True,
                    res.T_map_cam,
                    f"relocalized with {res.num_inliers}/"
                    f"{res.num_correspondences} inliers, RMS {res.rms_px:.2f} px, cluster {ci} of "
                    f"{len(clusters)} ({len(cluster)} keyframes of {F})",
                    (time.perf_counter() - t0) * 1e3,
                    res.num_inliers,
                    [int(i) for i in cluster],
                )
            reasons.append(f"cluster {ci} ({len(cluster)} keyframes): {why}")
        return fail("not relocalized: " + "; ".join(reasons), best_n, best_c)

    def _correspondences(self, qdesc: np.ndarray, frames) -> tuple[np.ndarray, np.ndarray]:
        """Query keypoints and map points matched against the frames (ratio test per frame), the closest
        descriptor match per query keypoint kept."""
        frames = [int(f) for f in frames]
        sizes = np.array([len(self.kp_desc[f]) for f in frames])
        if sizes.sum() == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3), np.float32)
        train = np.concatenate([self.kp_desc[f] for f in frames])
        sq = np.concatenate([self.kp_sqnorm[f] for f in frames])
        xyz = np.concatenate([self.kp_xyz[f] for f in frames])
        offs = np.r_[0, np.cumsum(sizes)]
        qi, ti, dist = match_frames(
            qdesc, train, offs, self.extractor.ratio, self.extractor.binary, None if self.extractor.binary else sq
        )
        if len(qi) == 0:
            return qi, np.zeros((0, 3), np.float32)
        order = np.lexsort((dist, qi))
        keep = order[np.r_[True, np.diff(qi[order]) != 0]]
        return qi[keep], xyz[ti[keep]]
