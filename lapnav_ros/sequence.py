"""A stereo sequence as arrays: what the in-process pipeline consumes and the tools produce.

``write_sequence_bag`` is the one writer of contract input bags (used by ``lapnav sim``, ``import-scared`` and
``import-folder``); ``read_sequence`` pairs left/right images by equal stamps and attaches ground truth.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

import msg_adapters as ma
from lapnav.camera import StereoCamera
from lapnav.errors import InputError
from lapnav.frames import StereoFrame  # noqa: F401  (re-exported)
from msg_adapters.stamps import ns_to_sec

from . import bags
from .sync import header_stamp_ns

LEFT_FRAME = "left_camera_optical_frame"
RIGHT_FRAME = "right_camera_optical_frame"


@dataclass
class SequenceInfo:
    camera: StereoCamera | None
    num_frames: int
    topics: dict
    gt_points: np.ndarray | None = None  # (N,3) in world
    has_gt_pose: bool = False
    has_gt_depth: bool = False
    missing: list[str] = field(default_factory=list)
    has_gt_instrument_mask: bool = False  # /ground_truth/instrument_mask (optional: not counted in ``missing``)
    has_gt_surface: bool = False  # per-frame /ground_truth/points after the rest cloud (deforming tissue)


def _per_frame_points(topics: dict) -> bool:
    """Whether /ground_truth/points holds the rest cloud then one cloud per left image (deforming tissue)."""
    n = topics.get(bags.GT_POINTS, (None, 0))[1]
    return n > 1 and bags.LEFT_IMAGE in topics and n == topics[bags.LEFT_IMAGE][1] + 1


def write_sequence_bag(
    path: str | os.PathLike,
    camera: StereoCamera,
    frames: Iterable[StereoFrame],
    gt_points: np.ndarray | None = None,
    encoding: str = "rgb8",
    progress=None,
    compress: bool = False,
) -> int:
    """Write a contract input bag; returns the number of frames written (``compress``: zstd MCAP chunks).
    A frame's ``gt_instrument_mask`` (when not None) goes to /ground_truth/instrument_mask (mono8, 255 =
    instrument, the frame's stamp). A frame's ``gt_surface`` (deforming tissue) goes to /ground_truth/points with
    the frame's stamp, after the rest cloud ``gt_points`` (written first, with frame 0's stamp)."""
    n = 0
    with bags.BagWriter(path, compress=compress) as w:
        for fr in frames:
            t = fr.stamp
            enc = encoding if fr.left.ndim == 3 else "mono8"
            w.write(bags.LEFT_INFO, ma.model_to_camera_info(camera.left, t, LEFT_FRAME), t)
            w.write(bags.LEFT_IMAGE, ma.array_to_image(_to_enc(fr.left, enc), enc, t, LEFT_FRAME), t)
            if fr.right is not None and camera.right is not None:
                w.write(bags.RIGHT_INFO, ma.model_to_camera_info(camera.right, t, RIGHT_FRAME), t)
                w.write(bags.RIGHT_IMAGE, ma.array_to_image(_to_enc(fr.right, enc), enc, t, RIGHT_FRAME), t)
            if fr.gt_pose is not None:
                w.write(bags.GT_POSE, ma.matrix_to_pose_stamped(fr.gt_pose, t, "world"), t)
            if fr.gt_depth is not None:
                w.write(
                    bags.GT_DEPTH, ma.array_to_image(np.asarray(fr.gt_depth, np.float32), "32FC1", t, LEFT_FRAME), t
                )
            mask = getattr(fr, "gt_instrument_mask", None)
            if mask is not None:  # only where instruments are simulated / known
                m8 = np.where(np.asarray(mask, bool), np.uint8(255), np.uint8(0))
                w.write(bags.GT_INSTRUMENT_MASK, ma.array_to_image(m8, "mono8", t, LEFT_FRAME), t)
            if n == 0 and gt_points is not None:
                w.write(
                    bags.GT_POINTS,
                    ma.xyz_to_pointcloud(np.asarray(gt_points, np.float32), stamp=t, frame_id="world"),
                    t,
                )
            surface = getattr(fr, "gt_surface", None)
            if surface is not None:
                w.write(
                    bags.GT_POINTS, ma.xyz_to_pointcloud(np.asarray(surface, np.float32), stamp=t, frame_id="world"), t
                )
            n += 1
            if progress:
                progress(n)
    return n


def _to_enc(img: np.ndarray, enc: str) -> np.ndarray:
    return img[..., ::-1] if enc == "bgr8" and img.ndim == 3 else img


def sequence_info(path: str | os.PathLike) -> SequenceInfo:
    """Camera, frame count, which ground truth exists, and the GT cloud (one pass over small topics)."""
    topics = bags.bag_topics(path)
    missing = [
        t
        for t in (
            bags.LEFT_IMAGE,
            bags.RIGHT_IMAGE,
            bags.LEFT_INFO,
            bags.RIGHT_INFO,
            bags.GT_POSE,
            bags.GT_DEPTH,
            bags.GT_POINTS,
        )
        if t not in topics
    ]
    if bags.LEFT_IMAGE not in topics:
        raise InputError(f"{path}: no {bags.LEFT_IMAGE} topic (topics: {', '.join(sorted(topics)) or 'none'})")
    left_info = right_info = None
    gt_points = None
    per_frame = _per_frame_points(topics)  # then the first cloud is the rest shape, the others its frames'
    want = [t for t in (bags.LEFT_INFO, bags.RIGHT_INFO, bags.GT_POINTS) if t in topics]
    for topic, _t, msg in bags.read_messages(path, want):
        if topic == bags.LEFT_INFO and left_info is None:
            left_info = msg
        elif topic == bags.RIGHT_INFO and right_info is None:
            right_info = msg
        elif topic == bags.GT_POINTS and not (per_frame and gt_points is not None):
            pts = ma.pointcloud_to_xyz(msg)
            gt_points = pts if gt_points is None else np.vstack([gt_points, pts])
        if (
            left_info is not None
            and (right_info is not None or bags.RIGHT_INFO not in topics)
            and (bags.GT_POINTS not in topics or (per_frame and gt_points is not None))
        ):
            break
    camera = None
    if left_info is not None:
        try:
            camera = ma.stereo_from_infos(left_info, right_info)
        except ma.AdapterError as e:
            raise InputError(f"{path}: {e}") from None
    return SequenceInfo(
        camera,
        topics[bags.LEFT_IMAGE][1],
        topics,
        gt_points,
        bags.GT_POSE in topics,
        bags.GT_DEPTH in topics,
        missing,
        bags.GT_INSTRUMENT_MASK in topics,
        per_frame,
    )


def read_sequence(path: str | os.PathLike, with_gt: bool = True) -> Iterator[StereoFrame]:
    """Stereo frames in stamp order; a left image without a right one of the same stamp gets right=None.
    Ground truth pose/depth/instrument mask are attached when they carry the same stamp (``gt_instrument_mask``:
    HxW bool, True where the mono8 mask is >= 128; None when the bag has no mask for that frame; ``gt_surface``:
    the frame's own /ground_truth/points in a bag of deforming tissue, None otherwise)."""
    present = bags.bag_topics(path)
    gt_topics = [bags.GT_POSE, bags.GT_DEPTH, bags.GT_INSTRUMENT_MASK] if with_gt else []
    rest_cloud = with_gt and _per_frame_points(present)  # its first cloud is skipped, the others attached
    if rest_cloud:
        gt_topics.append(bags.GT_POINTS)
    topics = [t for t in [bags.LEFT_IMAGE, bags.RIGHT_IMAGE] + gt_topics if t in present]
    pending: dict[int, dict] = {}
    order: list[int] = []
    idx = 0

    def emit(key):
        nonlocal idx
        d = pending.pop(key)
        # the same float as msg_adapters.stamp_to_sec of the message stamp (what the nodes see)
        fr = StereoFrame(
            ns_to_sec(key),
            d["left"],
            d.get("right"),
            d.get("pose"),
            d.get("depth"),
            idx,
            gt_instrument_mask=d.get("mask"),
            gt_surface=d.get("surface"),
        )
        idx += 1
        return fr

    for topic, _t, msg in bags.read_messages(path, topics):
        key = header_stamp_ns(msg)
        if key not in pending:
            pending[key] = {}
            order.append(key)
        slot = pending[key]
        if topic == bags.LEFT_IMAGE:
            slot["left"] = ma.image_to_pixels(msg)
        elif topic == bags.RIGHT_IMAGE:
            slot["right"] = ma.image_to_pixels(msg)
        elif topic == bags.GT_POSE:
            slot["pose"] = ma.pose_stamped_to_matrix(msg)
        elif topic == bags.GT_DEPTH:
            slot["depth"] = ma.image_to_array(msg).astype(np.float32)
        elif topic == bags.GT_INSTRUMENT_MASK:
            m = ma.image_to_array(msg)
            slot["mask"] = (m if m.ndim == 2 else m[..., 0]) >= 128
        elif topic == bags.GT_POINTS:
            if rest_cloud:
                rest_cloud = False  # the rest shape, written first
            else:
                slot["surface"] = ma.pointcloud_to_xyz(msg)
        # emit frames that are complete, or that are left far behind (bags are written stamp-ordered)
        while order and (
            ("left" in pending.get(order[0], {}) and len(pending) > 8) or _complete(pending.get(order[0], {}), topics)
        ):
            k = order.pop(0)
            if "left" in pending[k]:
                yield emit(k)
            else:
                pending.pop(k)
    for k in order:
        if k in pending and "left" in pending[k]:
            yield emit(k)


def _complete(slot: dict, topics: list[str]) -> bool:
    need = {"left", "right"} if bags.RIGHT_IMAGE in topics else {"left"}
    return (
        need <= slot.keys()
        and (bags.GT_POSE not in topics or "pose" in slot)
        and (bags.GT_DEPTH not in topics or "depth" in slot)
        and (bags.GT_INSTRUMENT_MASK not in topics or "mask" in slot)
        and (bags.GT_POINTS not in topics or "surface" in slot)
    )
