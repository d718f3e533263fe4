"""Breathing, heartbeat and pushes in the simulator (lapnav.sim.deformation): the rendered depth is the deformed
surface (ray casts checked against the rest surface + the field), the per-frame ground-truth cloud lies on it,
the field's mean translation is removed and its amplitude is what was asked, its frequencies are breathing's and
the heart's, pushes indent locally, keyframe scenes deform the same way, zero amplitude is the rigid flight bit
for bit, and the bag carries the per-frame clouds."""

from __future__ import annotations

import dataclasses
import hashlib

import cv2
import numpy as np
import pytest
import tifffile

from lapnav.errors import InputError
from lapnav.sim import SimConfig, simulate
from lapnav.sim.deformation import deformed_scene, plan_deformation
from lapnav.sim.sequence import prepare

SMALL = dict(width=128, height=96, frames=10, motion="follow", seed=1, noise_sigma=0.0, fps=4.0)
BREATH = dict(breathing_amplitude=0.0015, heartbeat=0.0004)


@pytest.fixture(scope="module")
def seq():
    return simulate(SimConfig(**SMALL, **BREATH))


def _world_points(fr, K):
    v, u = np.nonzero(np.isfinite(fr.gt_depth))
    z = fr.gt_depth[v, u].astype(np.float64)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    T = fr.gt_pose
    return P @ T[:3, :3].T + T[:3, 3]


def test_config():
    d = SimConfig()
    assert d.breathing_amplitude == 0 and d.heartbeat == 0 and d.pushes == 0
    assert d.breathing_hz == 0.25 and d.heartbeat_hz == 1.2
    for bad in (
        dict(breathing_amplitude=-0.001),
        dict(breathing_amplitude=0.03),
        dict(heartbeat=0.01),
        dict(breathing_hz=0),
        dict(breathing_spatial=0.001),
        dict(pushes=21),
    ):
        with pytest.raises(InputError):
            SimConfig(width=64, height=48, frames=2, **bad)


def test_zero_amplitude_is_the_rigid_flight():
    """All amplitudes 0 (other deformation fields changed): no gt_surface, and the bytes of the rigid flight
    recorded before deformation existed (test_sim_instruments' hash)."""
    photometric = dict(gain_range=(0.8, 1.2), gamma_range=(0.9, 1.1), blur_sigma_max=0.6)
    s = simulate(
        SimConfig(
            width=128,
            height=96,
            frames=5,
            motion="zoom_in",
            seed=1,
            breathing_hz=0.2,
            breathing_spatial=0.03,
            heartbeat_hz=1.0,
            deformation_seed=5,
            **photometric,
        )
    )
    assert s.deformation is None and all(f.gt_surface is None for f in s.frames)
    h = hashlib.sha256()
    for f in s.frames:
        for a in (f.left, f.right, f.gt_depth, f.gt_pose):
            h.update(np.ascontiguousarray(a).tobytes())
    h.update(np.ascontiguousarray(s.gt_points).tobytes())
    assert h.hexdigest() == "974a0582e9f1633ba2a7bb5ece83f7a3cc44c94d7bf90fc59ee9dc25a73c2dc3"


def test_depth_is_the_deformed_surface(seq):
    """Every pixel's depth back-projects onto rest surface + field at its stamp (1 um: the bilinear grid of the
    moved nodes vs the smooth field), exactly onto the deformed grid, and not onto the rest surface."""
    rigid = simulate(SimConfig(**SMALL))
    K = seq.camera.K
    plan = seq.deformation
    moved = 0
    for fr, f0 in zip(seq.frames, rigid.frames):
        assert np.array_equal(fr.gt_pose, f0.gt_pose)
        X = _world_points(fr, K)
        assert len(X) > 0.95 * fr.gt_depth.size
        h0, _, _ = seq.scene.sample_height(X[:, 0], X[:, 1])
        expect = h0 + plan.field(X[:, 0], X[:, 1], fr.stamp)
        err = np.abs(X[:, 2] - expect)
        assert err.max() < 1e-6, (fr.index, err.max())
        hd, _, _ = deformed_scene(seq.scene, plan, fr.stamp).sample_height(X[:, 0], X[:, 1])
        assert np.abs(X[:, 2] - hd).max() < 2e-7
        moved = max(moved, float(np.nanmax(np.abs(fr.gt_depth - f0.gt_depth))))
    assert moved > 0.001


def test_gt_surface_on_the_surface_mean_removed(seq):
    """gt_surface: the rest cloud's points, in order, moved along z onto the deformed grid; the field's mean
    and tilt (least-squares plane) over the reference points are 0 and its largest magnitude there is the
    amplitude (breathing alone, at the breathing peak)."""
    plan = seq.deformation
    for fr in seq.frames:
        s = fr.gt_surface
        assert s.shape == seq.gt_points.shape and s.dtype == np.float32
        assert np.array_equal(s[:, :2], seq.gt_points[:, :2])
        hd, _, _ = deformed_scene(seq.scene, plan, fr.stamp).sample_height(s[:, 0].astype(float), s[:, 1].astype(float))
        assert np.abs(hd - s[:, 2]).max() < 1e-8
        d = plan.field(plan.ref[:, 0], plan.ref[:, 1], fr.stamp)
        A = np.c_[np.ones(len(d)), plan.ref]
        assert np.abs(np.linalg.lstsq(A, d, rcond=None)[0]).max() < 1e-12
    cfg = SimConfig(**SMALL, breathing_amplitude=0.004)
    scene, cam, poses, gt = prepare(cfg)
    p = plan_deformation(cfg, gt, poses)
    t_peak = (np.pi / 2 - p.breathing_phase) / (2 * np.pi * p.breathing_hz)
    d = p.field(p.ref[:, 0], p.ref[:, 1], t_peak)
    assert np.abs(d).max() == pytest.approx(0.004, rel=1e-9)
    assert d.max() - d.min() > 0.004  # it spans +- the amplitude between regions, not a translation
    assert np.abs(p.field(gt[:, 0], gt[:, 1], t_peak)).max() < 0.0042


def test_frequencies():
    """A point's displacement over 40 s has its spectral peak at the breathing rate (breathing alone), at the
    heart rate (heartbeat alone, near its centre), and both with both."""
    cfg = SimConfig(**SMALL, breathing_amplitude=0.0015, breathing_hz=0.22)
    _, _, poses, gt = prepare(cfg)
    p = plan_deformation(cfg, gt, poses)
    t = np.arange(0, 40, 1 / 15)
    far = gt[np.argmax(np.hypot(gt[:, 0] - p.heart_center[0], gt[:, 1] - p.heart_center[1]))]
    near = gt[np.argmin(np.hypot(gt[:, 0] - p.heart_center[0], gt[:, 1] - p.heart_center[1]))]
    f = np.fft.rfftfreq(len(t), 1 / 15)
    for pt in (far, near):
        x = np.array([p.field(pt[0], pt[1], s) for s in t])
        spec = np.abs(np.fft.rfft(x - x.mean()))
        assert f[np.argmax(spec)] == pytest.approx(0.22, abs=0.03)
    # the heartbeat alone
    cfg = SimConfig(**SMALL, heartbeat=0.0004)
    p = plan_deformation(cfg, gt, poses)
    x = np.array([p.field(near[0], near[1], s) for s in t])
    spec = np.abs(np.fft.rfft(x - x.mean()))
    assert f[np.argmax(spec)] == pytest.approx(1.2, abs=0.03)
    assert np.abs(x).max() <= 0.0004 + 1e-12
    cfg = SimConfig(**SMALL, breathing_amplitude=0.0015, breathing_hz=0.22, heartbeat=0.0004)
    p = plan_deformation(cfg, gt, poses)
    x = np.array([p.field(near[0], near[1], s) for s in t])
    spec = np.abs(np.fft.rfft(x - x.mean()))
    for hz in (0.22, 1.2):
        k = int(np.argmin(np.abs(f - hz)))
        assert spec[k] > 5 * np.median(spec)


def test_pushes_indent_locally():
    cfg = SimConfig(**{**SMALL, "frames": 40, "fps": 8.0}, pushes=2)
    _, _, poses, gt = prepare(cfg)
    p = plan_deformation(cfg, gt, poses)
    assert len(p.pushes) == 2
    for push in p.pushes:
        assert 0.002 * 0.99 <= push.depth <= 0.010 and 0.005 <= push.sigma <= 0.010
        assert cfg.start_time <= push.start and push.start + push.duration <= cfg.start_time + 40 / 8.0 + 1e-9
        mid = push.start + push.duration / 2
        d = p.field(gt[:, 0], gt[:, 1], mid)
        r = np.hypot(gt[:, 0] - push.center[0], gt[:, 1] - push.center[1])
        inside = d[r < 0.2 * push.sigma]
        if len(inside):  # into the tissue (+z) by about its depth, far away (the mean removed) nearly nothing
            assert inside.min() > 0.8 * push.depth
        assert np.abs(d[r > 4 * push.sigma]).max() < 0.35 * push.depth
    before = p.field(gt[:, 0], gt[:, 1], cfg.start_time + 0.0)
    if all(q.start > cfg.start_time for q in p.pushes):
        assert np.abs(before).max() == 0


@pytest.fixture(scope="module")
def plane_keyframe(tmp_path_factory):
    root = tmp_path_factory.mktemp("kf") / "plane"
    root.mkdir()
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur((rng.uniform(0, 255, (200, 240, 3))).astype(np.uint8), (0, 0), 1.5)
    v, u = np.mgrid[0:200, 0:240].astype(np.float32)
    disp = (30.0 + 0.03 * u - 0.02 * v).astype(np.float32)
    cv2.imwrite(str(root / "left.png"), tex)
    cv2.imwrite(str(root / "right.png"), tex)
    tifffile.imwrite(str(root / "disparity.tiff"), disp)
    return root


def test_keyframe_scene_breathes(plane_keyframe):
    """A real-texture (mesh) scene: the depth is the rasterised mesh whose every vertex moved by the field at its
    (x, y) (moved here, independently); it back-projects onto the rest plane + the field (to the keyframe
    smoothing's departure from a plane, some um at its border); gt_surface is the moved seen vertices."""
    from lapnav.sim import keyframe as kf

    cfg = SimConfig(width=96, height=80, frames=6, motion="follow", scene_from=str(plane_keyframe), **BREATH)
    s = simulate(cfg)
    V = s.scene.vertices.reshape(200, 240, 3)[4:-4, 4:-4].reshape(-1, 3)  # inside the keyframe's border
    A = np.c_[V[:, 0], V[:, 1], np.ones(len(V))]
    coef, *_ = np.linalg.lstsq(A, V[:, 2], rcond=None)  # the rest mesh is a plane z = a x + b y + c
    assert np.abs(A @ coef - V[:, 2]).max() < 1e-5
    moved = 0.0
    for fr in s.frames:
        v = s.scene.vertices.copy()
        v[:, 2] += s.deformation.field(v[:, 0], v[:, 1], fr.stamp)  # NaN vertices stay NaN
        T = fr.gt_pose
        _, depth = kf.render_view(dataclasses.replace(s.scene, vertices=v), s.camera.K, T, 96, 80)
        assert np.array_equal(depth, fr.gt_depth, equal_nan=True)
        X = _world_points(fr, s.camera.K)
        assert len(X) > 1000
        rest = np.c_[X[:, 0], X[:, 1], np.ones(len(X))] @ coef
        err = np.abs(X[:, 2] - rest - s.deformation.field(X[:, 0], X[:, 1], fr.stamp))
        assert np.median(err) < 1e-6 and np.percentile(err, 95) < 1e-5
        moved = max(moved, float(np.abs(X[:, 2] - rest).max()))
        assert np.array_equal(fr.gt_surface[:, :2], s.gt_points[:, :2])
        assert np.abs(fr.gt_surface - s.deformation.move(s.gt_points, fr.stamp)).max() == 0
    assert moved > 5e-4


@pytest.mark.ros
def test_bag_per_frame_points(seq, tmp_path):
    """Bags: the rest cloud first, then one /ground_truth/points per frame with its stamp; sequence_info's
    gt_points is the rest cloud, read_sequence attaches each frame's; the command writes them."""
    from lapnav_ros import bags
    from lapnav_ros.cli.main import main
    from lapnav_ros.sequence import read_sequence, sequence_info, write_sequence_bag

    out = tmp_path / "bag"
    write_sequence_bag(out, seq.camera, seq.frames[:4], seq.gt_points)
    info = sequence_info(out)
    assert info.topics[bags.GT_POINTS][1] == 5 and info.has_gt_surface and not info.missing
    assert np.array_equal(info.gt_points, seq.gt_points)
    back = list(read_sequence(out))
    assert len(back) == 4
    for a, b in zip(seq.frames, back):
        assert b.stamp == pytest.approx(a.stamp) and np.array_equal(a.gt_surface, b.gt_surface)
        assert np.array_equal(a.gt_depth, b.gt_depth, equal_nan=True)
    rigid = tmp_path / "rigid"
    write_sequence_bag(
        rigid, seq.camera, [type(f)(f.stamp, f.left, f.right, f.gt_pose) for f in seq.frames[:3]], seq.gt_points
    )
    assert not sequence_info(rigid).has_gt_surface
    assert all(f.gt_surface is None for f in read_sequence(rigid))
    args = ["sim", "--frames", "3", "--width", "64", "--height", "48", "--quiet", "-o", str(tmp_path / "c")]
    assert main([*args, "--breathing-amplitude", "1.5", "--heartbeat", "0.4", "--pushes", "1", "--compress"]) == 0
    info = sequence_info(tmp_path / "c")
    assert info.has_gt_surface
    frames = list(read_sequence(tmp_path / "c"))
    assert len(frames) == 3 and all(f.gt_surface.shape == info.gt_points.shape for f in frames)
    assert max(np.abs(f.gt_surface[:, 2] - info.gt_points[:, 2]).max() for f in frames) > 1e-4
