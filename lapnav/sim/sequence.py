"""A simulated stereo sequence with full ground truth (poses, depth, surface cloud)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import StereoCamera
from ..frames import StereoFrame
from .config import SimConfig
from .deformation import DeformationPlan, deformed_scene, deforms, plan_deformation
from .glitch import FOREIGN_SEED_OFFSET, apply_to_trajectory, glitch_at
from .instruments import InstrumentPlan, plan_instruments
from .instruments import render_frame as render_with_instruments
from .motion import trajectory
from .render import cast_rays, render_frame, to_image
from .rig import border_pixels, make_camera, ray_directions
from .scene import TissueScene, make_scene


@dataclass
class SimSequence:
    camera: StereoCamera  # rectified (D=0, R=I), right P[0,3] = -fx*B
    frames: list[StereoFrame]  # with gt_pose (T_world_cam, left optical) and gt_depth (m, NaN none)
    gt_points: np.ndarray  # (N,3) float32 world points of the tissue seen by the flight (cfg.gt_spacing apart)
    config: SimConfig
    scene: TissueScene | None = None  # the surface itself (render_frame(scene, camera, T, config) renders any pose;
    # a lapnav.sim.keyframe.KeyframeScene with config.scene_from)
    poses: np.ndarray | None = None  # (frames, 4, 4) T_world_cam, the same as the frames' gt_pose
    instruments: InstrumentPlan | None = None  # config.instruments > 0: the instruments' models and motion (their
    # frames carry gt_instrument_mask(_right) and tissue_depth; gt_depth is what the camera sees)
    deformation: DeformationPlan | None = None  # breathing / heartbeat / pushes (lapnav.sim.deformation): the
    # frames carry gt_surface (gt_points moved to their stamp) and are rendered on the deformed tissue


def seen_mask_points(scene: TissueScene, camera: StereoCamera, poses: np.ndarray, spacing: float) -> np.ndarray:
    """Grid points of the surface (exactly on it, ``spacing`` apart) inside the union of the left views.

    The surface is a height field seen without occlusion, so a view's footprint on the (x, y) plane is the
    region enclosed by the hits of its image-border rays; the footprints are filled on a cell grid."""
    step = max(1, int(round(spacing / scene.texel)))
    m = (scene.n - 1) // step + 1
    cell = scene.texel * step
    mask = np.zeros((m, m), np.uint8)
    u, v = border_pixels(camera.width, camera.height, step=max(2, camera.width // 64))
    dirs = ray_directions(camera.K, u, v)
    for T in poses:
        t, pts = cast_rays(scene, T, dirs)
        pts = pts[np.isfinite(t)]
        if len(pts) < 3:
            continue
        poly = np.round((pts[:, :2] - scene.origin) / cell * 16).astype(np.int32)  # 4 fractional bits
        cv2.fillPoly(mask, [poly.reshape(-1, 1, 2)], 1, cv2.LINE_8, 4)
    idx = np.arange(0, scene.n, step)
    jj, ii = np.nonzero(mask)
    X = scene.origin + idx[ii] * scene.texel
    Y = scene.origin + idx[jj] * scene.texel
    Z = scene.height[idx[jj], idx[ii]]
    return np.stack([X, Y, Z], -1).astype(np.float32)


def iter_frames(
    cfg: SimConfig,
    scene: TissueScene | None = None,
    camera: StereoCamera | None = None,
    poses: np.ndarray | None = None,
    indices=None,
    instruments: InstrumentPlan | None = None,
    deformation: DeformationPlan | None = None,
    gt_points: np.ndarray | None = None,
) -> Iterator[StereoFrame]:
    """Render the sequence frame by frame (memory stays one frame; ``simulate`` keeps them all); ``indices``
    (optional): only those frames, in that order. With ``cfg.scene_from`` the scene is that keyframe's
    (lapnav.sim.keyframe); glitches apply to either scene. With ``cfg.instruments`` the instruments of
    ``instruments`` (default: ``plan_instruments`` of these poses) are in the view (lapnav.sim.instruments): the
    frames carry ``gt_instrument_mask`` (``_right``) and ``tissue_depth``, and ``gt_depth`` is what the camera sees
    (blocked views: an empty mask). With breathing, heartbeat or pushes (lapnav.sim.deformation) every frame is
    rendered on the tissue deformed to its stamp (``deformation``, default: ``plan_deformation`` over
    ``gt_points``, default: ``prepare``'s) and carries ``gt_surface``, the ground-truth cloud moved there."""
    if cfg.scene_from:
        from . import keyframe as kf

        scene = kf.make_keyframe_scene(cfg) if scene is None else scene
        poses = apply_to_trajectory(kf.trajectory(scene, cfg), cfg.glitches) if poses is None else poses
        draw = kf.render_frame
    else:
        scene = make_scene(cfg.seed) if scene is None else scene
        poses = apply_to_trajectory(trajectory(cfg), cfg.glitches) if poses is None else poses
        draw = render_frame
    camera = make_camera(cfg) if camera is None else camera
    plan = None
    if cfg.instruments:
        plan = plan_instruments(cfg, scene, camera, poses) if instruments is None else instruments
    plan_d = None
    if deforms(cfg):
        gt_points = _gt_points(cfg, scene, camera, poses) if gt_points is None else gt_points
        plan_d = plan_deformation(cfg, gt_points, poses) if deformation is None else deformation
    foreign = None
    for i in range(len(poses)) if indices is None else indices:
        T = poses[i]
        g = glitch_at(cfg.glitches, i)
        stamp = cfg.start_time + i / cfg.fps
        extra = {}
        if g is not None and g.kind in ("blackout", "reinsert"):  # view blocked: dark noise, no depth
            rng = np.random.default_rng([int(cfg.seed), i, 0xB1AC])
            zero = np.zeros((camera.height, camera.width, 3), np.float32)
            left = to_image(zero, None, 1.0, 1.0, 0.0, cfg.noise_sigma, rng)
            right = to_image(zero, None, 1.0, 1.0, 0.0, cfg.noise_sigma, rng)
            depth = np.full((camera.height, camera.width), np.nan, np.float32)
            if plan is not None:
                none = np.zeros((camera.height, camera.width), bool)
                extra = dict(gt_instrument_mask=none, tissue_depth=depth.copy(), gt_instrument_mask_right=none.copy())
        else:
            if g is not None and g.kind == "foreign":  # another (procedural) scene
                foreign = make_scene(cfg.seed + FOREIGN_SEED_OFFSET) if foreign is None else foreign
                where, paint = foreign, render_frame
            else:
                where, paint = deformed_scene(scene, plan_d, stamp), draw
            if plan is None:
                left, right, depth = paint(where, camera, T, cfg, i)
            else:
                f = render_with_instruments(where, camera, T, cfg, i, plan.parts(i))
                left, right, depth = f.left, f.right, f.depth
                extra = dict(
                    gt_instrument_mask=f.mask, tissue_depth=f.tissue_depth, gt_instrument_mask_right=f.mask_right
                )
            if g is not None and g.kind == "blur":
                left, right = (cv2.GaussianBlur(im, (0, 0), g.value) for im in (left, right))
        if plan_d is not None:
            extra["gt_surface"] = plan_d.move(gt_points, stamp)
        yield StereoFrame(
            stamp=stamp,
            left=left,
            right=right,
            gt_pose=T.copy(),
            gt_depth=depth,
            index=i,
            **extra,
        )


def _gt_points(cfg: SimConfig, scene, camera: StereoCamera, poses: np.ndarray) -> np.ndarray:
    """The rest-shape ground-truth cloud of a flight (``prepare``'s), for a scene and poses already made."""
    seen = [
        T
        for i, T in enumerate(poses)
        if glitch_at(cfg.glitches, i) is None or glitch_at(cfg.glitches, i).kind == "blur"
    ]  # the flight's own tissue: not blocked or foreign views
    seen = np.asarray(seen).reshape(-1, 4, 4)
    if cfg.scene_from:
        from . import keyframe as kf

        return kf.seen_points(scene, camera, seen)
    return seen_mask_points(scene, camera, seen, cfg.gt_spacing)


def prepare(cfg: SimConfig) -> tuple[TissueScene, StereoCamera, np.ndarray, np.ndarray]:
    """(scene, camera, poses, gt_points) of a configuration, before any frame is rendered (``cfg.scene_from``:
    a ``KeyframeScene`` and the mesh vertices the flight sees; with deformation: the rest shape's)."""
    if cfg.scene_from:
        from . import keyframe as kf

        scene = kf.make_keyframe_scene(cfg)
        poses = apply_to_trajectory(kf.trajectory(scene, cfg), cfg.glitches)
    else:
        scene = make_scene(cfg.seed)
        poses = apply_to_trajectory(trajectory(cfg), cfg.glitches)
    camera = make_camera(cfg)
    return scene, camera, poses, _gt_points(cfg, scene, camera, poses)


def simulate(cfg: SimConfig, progress: Callable[[int], None] | None = None) -> SimSequence:
    """Render the whole sequence (about 3.3 MB of arrays per frame at 640x512)."""
    scene, camera, poses, gt = prepare(cfg)
    plan = plan_instruments(cfg, scene, camera, poses)
    plan_d = plan_deformation(cfg, gt, poses)
    frames = []
    for fr in iter_frames(cfg, scene, camera, poses, instruments=plan, deformation=plan_d, gt_points=gt):
        frames.append(fr)
        if progress:
            progress(len(frames))
    return SimSequence(
        camera=camera,
        frames=frames,
        gt_points=gt,
        config=cfg,
        scene=scene,
        poses=poses,
        instruments=plan,
        deformation=plan_d,
    )
