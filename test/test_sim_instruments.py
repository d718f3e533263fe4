"""Simulated laparoscopic instruments (lapnav.sim.instruments): the exact mask and depth of a z-buffered ray cast,
left/right consistency, the tissue left as it was around them, coverage, tip speed, no penetration of the tissue
(or of another instrument), jaws, keyframe scenes, ``instruments=0`` unchanged, and the bag topic."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest
import tifffile

from lapnav.errors import InputError
from lapnav.sim import SimConfig, simulate
from lapnav.sim import instruments as ins
from lapnav.sim.rig import right_pose
from lapnav.sim.sequence import prepare

SMALL = dict(width=128, height=96, frames=16, motion="follow", seed=1, noise_sigma=0.0)


@pytest.fixture(scope="module")
def seq():
    return simulate(SimConfig(**SMALL, instruments=2))


@pytest.fixture(scope="module")
def seq0():
    return simulate(SimConfig(**SMALL))


def _rays(K, u, v):
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(np.shape(u))], -1)


def test_config():
    assert SimConfig().instruments == 0
    for bad in (
        dict(instruments=4),
        dict(instruments=-1),
        dict(instrument_coverage=0.5),
        dict(instrument_speed=0),
        dict(instrument_nearest=0.05),
    ):
        with pytest.raises(InputError):
            SimConfig(width=64, height=48, frames=2, **bad)
    assert ins.default_coverage(2) == pytest.approx(0.10)


def test_instruments_0_is_unchanged(seq0):
    """No instrument fields, and the bytes of a sequence recorded before instruments existed."""
    fr = seq0.frames[0]
    assert fr.gt_instrument_mask is None and fr.tissue_depth is None and fr.gt_instrument_mask_right is None
    assert seq0.instruments is None
    photometric = dict(gain_range=(0.8, 1.2), gamma_range=(0.9, 1.1), blur_sigma_max=0.6)
    s = simulate(SimConfig(width=128, height=96, frames=5, motion="zoom_in", seed=1, **photometric))
    h = hashlib.sha256()
    for f in s.frames:
        for a in (f.left, f.right, f.gt_depth, f.gt_pose):
            h.update(np.ascontiguousarray(a).tobytes())
    h.update(np.ascontiguousarray(s.gt_points).tobytes())
    assert h.hexdigest() == "974a0582e9f1633ba2a7bb5ece83f7a3cc44c94d7bf90fc59ee9dc25a73c2dc3"


def test_mask_is_the_zbuffer_of_an_exact_cast(seq, seq0):
    cam = seq.camera
    for fr, f0 in zip(seq.frames, seq0.frames):
        m, d, t = fr.gt_instrument_mask, fr.gt_depth, fr.tissue_depth
        assert m.dtype == bool and m.shape == (cam.height, cam.width) and m.any()
        assert np.array_equal(t, f0.gt_depth, equal_nan=True)  # the tissue's depth is that of the tissue alone
        assert np.array_equal(m, (d < t) | (np.isnan(t) & np.isfinite(d)))
        assert np.array_equal(d[~m], t[~m], equal_nan=True)
        parts = seq.instruments.parts(fr.index)
        full = ins.cast_instruments(parts, cam.K, fr.gt_pose, cam.width, cam.height, full=True)
        box = ins.cast_instruments(parts, cam.K, fr.gt_pose, cam.width, cam.height)
        assert np.array_equal(full.depth, box.depth) and np.array_equal(full.material, box.material)
        inst = full.depth.astype(np.float32)
        assert np.array_equal(m, (inst < t) | (np.isnan(t) & np.isfinite(inst)))
        assert np.array_equal(d[m], inst[m])
        # the instruments are in front of the tissue and shaded apart from it; elsewhere the image is the tissue's
        assert np.array_equal(fr.left[~m], f0.left[~m]) and not np.array_equal(fr.left[m], f0.left[m])
        assert np.array_equal(fr.right[~fr.gt_instrument_mask_right], f0.right[~fr.gt_instrument_mask_right])


def _infinite_cylinder_t(o, d, p0, a, r):
    """Nearer root of |(o + t d - p0) x a| = r (world frame, float64): the test's own ray-cylinder formula."""
    w = np.cross(o - p0, a)
    v = np.cross(d, a)
    A, B, C = v @ v, 2 * v @ w, w @ w - r * r
    disc = B * B - 4 * A * C
    return (-B - np.sqrt(disc)) / (2 * A) if disc >= 0 else np.nan


def test_depth_is_the_first_ray_hit(seq):
    """At sampled instrument pixels, the depth is on an instrument surface (exact signed distance), nothing of an
    instrument lies before it along the ray, and on a shaft it is the analytic ray-cylinder root."""
    cam = seq.camera
    rng = np.random.default_rng(0)
    checked_shaft = 0
    for fr in seq.frames[::3]:
        T = fr.gt_pose
        parts = seq.instruments.parts(fr.index)
        flat = [p for pp in parts for p in pp]
        view = ins.cast_instruments(parts, cam.K, T, cam.width, cam.height, full=True)
        vv, uu = np.nonzero(fr.gt_instrument_mask)
        pick = rng.choice(len(vv), size=min(60, len(vv)), replace=False)
        for v, u in zip(vv[pick], uu[pick]):
            z = view.depth[v, u]
            d = T[:3, :3] @ _rays(cam.K, float(u), float(v))
            o = T[:3, 3]
            X = o + z * d
            assert abs(ins.signed_distance(flat, X)[0]) < 1e-9
            before = o + np.linspace(0.02, 1 - 1e-6, 400)[:, None] * z * d
            assert ins.signed_distance(flat, before).min() > 0
            for p in flat:
                if isinstance(p, ins.Cylinder) and p.length > 0.02:  # a shaft
                    s = (X - p.p0) @ p.axis
                    r = np.linalg.norm(X - p.p0 - s * p.axis)
                    if 0 < s < p.length and abs(r - p.radius) < 1e-9:
                        assert _infinite_cylinder_t(o, d, p.p0, p.axis, p.radius) == pytest.approx(z, abs=1e-10)
                        checked_shaft += 1
            assert fr.gt_depth[v, u] == np.float32(z)
    assert checked_shaft > 20


def test_left_right_consistent(seq):
    """A left instrument pixel's point projects into the right view's instrument mask (rectified rig)."""
    cam = seq.camera
    fb = cam.K[0, 0] * cam.baseline
    hits = total = 0
    for fr in seq.frames:
        inner = cv2.erode(fr.gt_instrument_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        vv, uu = np.nonzero(inner)
        ur = np.round(uu - fb / fr.gt_depth[vv, uu]).astype(int)
        ok = (ur >= 0) & (ur < cam.width)
        hits += int(fr.gt_instrument_mask_right[vv[ok], ur[ok]].sum())
        total += int(ok.sum())
        # and the right mask is the right camera's own cast
        Tr = right_pose(fr.gt_pose, cam.baseline)
        view = ins.cast_instruments(seq.instruments.parts(fr.index), cam.K, Tr, cam.width, cam.height)
        assert fr.gt_instrument_mask_right[np.isfinite(view.depth)].mean() > 0.9
    assert total > 1000 and hits / total > 0.99


@pytest.fixture(scope="module")
def flights():
    """Plans (no rendering) of 6 s flights: N = 1, 2, 3 at the default coverage, N = 3 at 0.3, and N = 2 at 0.3
    with the tips allowed nearer the lens (instrument_nearest 0.2)."""
    out = {}
    for key, motion, n, cov, near in (
        ("1", "random", 1, 0.0, 0.35),
        ("2", "zoom_out", 2, 0.0, 0.35),
        ("3", "loop", 3, 0.0, 0.35),
        ("large", "follow", 3, 0.3, 0.35),
        ("near", "follow", 2, 0.3, 0.2),
    ):
        cfg = SimConfig(
            width=320,
            height=256,
            frames=90,
            motion=motion,
            seed=2,
            instruments=n,
            instrument_coverage=cov,
            instrument_nearest=near,
        )
        scene, cam, poses, _ = prepare(cfg)
        out[key] = (cfg, scene, cam, poses, ins.plan_instruments(cfg, scene, cam, poses))
    return out


def test_coverage_follows_the_target(flights, seq):
    for key, (cfg, _s, _c, _p, plan) in flights.items():
        cov = plan.coverage
        if key == "large":
            assert 0.15 < cov.mean() < 0.35 and cov.max() <= 0.40
        elif key == "near":  # nearer the lens than the same flight at the default bound covers more
            far = ins.plan_instruments(SimConfig(**{**cfg.__dict__, "instrument_nearest": 0.35}), _s, _c, _p)
            assert cov.mean() > 0.22 and cov.mean() > 1.15 * far.coverage.mean(), (cov.mean(), far.coverage.mean())
            assert cov.max() <= 0.45
        else:
            target = ins.default_coverage(cfg.instruments)
            assert abs(cov.mean() - target) < 0.25 * target
            assert 0.045 <= cov.min() and cov.max() <= 0.40
    full = np.array([f.gt_instrument_mask.mean() for f in seq.frames])  # the rendered masks, N = 2
    assert 0.05 <= full.min() and full.max() <= 0.2


def test_motion_is_bounded_and_the_ports_unseen(flights):
    for cfg, _scene, cam, poses, plan in flights.values():
        v = np.linalg.norm(np.diff(plan.tips, axis=0), axis=2) * cfg.fps
        assert v.max() <= 0.030
        ends = np.stack([plan.jaw_tips(i) for i in range(len(poses))])
        assert (np.linalg.norm(np.diff(ends, axis=0), axis=3) * cfg.fps).max() <= 0.036
        assert np.ptp(np.linalg.norm(plan.tips - np.array([m.port for m in plan.models]), axis=2), axis=0).min() > 0.003
        for m in plan.models:  # the port is outside every view
            P = np.einsum("nji,nj->ni", poses[:, :3, :3], m.port - poses[:, :3, 3])
            with np.errstate(divide="ignore", invalid="ignore"):
                u = cam.K[0, 0] * P[:, 0] / P[:, 2] + cam.K[0, 2]
                w = cam.K[1, 1] * P[:, 1] / P[:, 2] + cam.K[1, 2]
            assert not ((P[:, 2] > 0) & (u >= 0) & (u < cam.width) & (w >= 0) & (w < cam.height)).any()


def test_tissue_touched_never_penetrated_and_instruments_apart(flights):
    for key, (cfg, scene, _c, poses, plan) in flights.items():
        surf = ins.surface_of(scene, cfg)
        lowest = []
        for i in range(0, len(poses), 2):
            parts = plan.parts(i)
            low = [np.nanmin(surf.clearance(ins.surface_points(p, dense=True))) for p in parts]
            assert min(low) >= -1e-7, (key, i)
            lowest.append(min(low))
            for a in range(len(parts)):
                for b in range(a + 1, len(parts)):
                    assert ins.instrument_gap(parts[a], parts[b]) >= 0, (key, i, a, b)
        if key not in ("large", "near"):  # at the default coverage the instruments come down onto the tissue
            assert min(lowest) < 5e-4


def test_tips_never_nearer_the_lens_than_instrument_nearest(flights):
    for key, (cfg, _scene, _cam, poses, plan) in flights.items():
        far = ins._Planner(cfg, _cam, poses, ins.surface_of(_scene, cfg)).distance  # the camera's tissue distance
        z = np.einsum("nkj,nj->nk", plan.tips - poses[:, None, :3, 3], poses[:, :3, 2])  # tip depth per frame
        ratio = (z / (cfg.instrument_nearest * far[:, None])).min()  # (the speed limit and lifts move it a little)
        assert ratio >= 0.95, (key, ratio)


def test_jaws_open_and_close(flights, seq):
    for *_, plan in flights.values():
        jaw_max = np.array([m.jaw_max for m in plan.models])
        assert ((plan.jaw >= -1e-12) & (plan.jaw <= jaw_max + 1e-12)).all()
        assert (plan.jaw.max(0) >= 0.8 * jaw_max).all() and (plan.jaw.min(0) <= 0.1 * jaw_max).all()
    # the rendered jaws: their far ends part and meet
    ends = np.stack([seq.instruments.jaw_tips(i) for i in range(len(seq.frames))])  # (F, N, 2, 3)
    gap = np.linalg.norm(ends[:, :, 0] - ends[:, :, 1], axis=2)
    assert (np.ptp(gap, axis=0) > 0.002).any()


@pytest.fixture(scope="module")
def plane_keyframe(tmp_path_factory):
    """A pair folder whose GT disparity is a slanted plane, textured (as test_sim_keyframe's)."""
    root = tmp_path_factory.mktemp("kf") / "plane"
    root.mkdir()
    rng = np.random.default_rng(5)
    tex = cv2.resize(rng.integers(0, 255, (50, 60, 3), dtype=np.uint8), (240, 200), interpolation=cv2.INTER_CUBIC)
    v, u = np.mgrid[0:200, 0:240].astype(np.float32)
    disp = (30.0 + 0.03 * u - 0.02 * v).astype(np.float32)
    cv2.imwrite(str(root / "left.png"), tex)
    cv2.imwrite(str(root / "right.png"), tex)
    tifffile.imwrite(str(root / "disparity.tiff"), disp)
    return root


def test_keyframe_scene_with_instruments(plane_keyframe):
    cfg = SimConfig(width=96, height=80, frames=8, motion="follow", scene_from=str(plane_keyframe), instruments=1)
    s = simulate(cfg)
    surf = ins.surface_of(s.scene, cfg)
    for fr in s.frames:
        m, d, t = fr.gt_instrument_mask, fr.gt_depth, fr.tissue_depth
        assert m.any() and np.array_equal(m, (d < t) | (np.isnan(t) & np.isfinite(d)))
        for parts in s.instruments.parts(fr.index):
            assert np.nanmin(surf.clearance(ins.surface_points(parts, dense=True))) >= -1e-6


@pytest.mark.ros
def test_bag_topic_round_trip(seq, tmp_path):
    """/ground_truth/instrument_mask: mono8, 0/255, the images' stamps, read back on each frame (rosbags reads
    the raw topic; the writer and read_sequence are lapnav_ros')."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from lapnav_ros import bags
    from lapnav_ros.cli.main import main
    from lapnav_ros.sequence import read_sequence, sequence_info, write_sequence_bag

    out = tmp_path / "bag"
    write_sequence_bag(out, seq.camera, seq.frames[:4], seq.gt_points)
    ts = get_typestore(Stores.ROS2_JAZZY)
    stamps = {bags.LEFT_IMAGE: [], bags.GT_INSTRUMENT_MASK: []}
    masks = []
    with Reader(out) as r:
        for c, _t, raw in r.messages():
            if c.topic in stamps:
                msg = ts.deserialize_cdr(raw, c.msgtype)
                stamps[c.topic].append((msg.header.stamp.sec, msg.header.stamp.nanosec))
                if c.topic == bags.GT_INSTRUMENT_MASK:
                    assert msg.encoding == "mono8" and msg.header.frame_id == "left_camera_optical_frame"
                    a = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, : msg.width]
                    assert set(np.unique(a)) <= {0, 255}
                    masks.append(a == 255)
    assert stamps[bags.GT_INSTRUMENT_MASK] == stamps[bags.LEFT_IMAGE] and len(masks) == 4
    for a, fr in zip(masks, seq.frames):
        assert np.array_equal(a, fr.gt_instrument_mask)
    for f in out.glob("*.mcap"):
        n, missing, damage = bags.chunk_report(f)
        assert n > 0 and missing == 0 and damage is None
    info = sequence_info(out)
    assert info.has_gt_instrument_mask and not info.missing
    back = list(read_sequence(out))
    assert len(back) == 4
    for a, b in zip(seq.frames, back):
        assert np.array_equal(a.gt_instrument_mask, b.gt_instrument_mask)
        assert np.array_equal(a.gt_depth, b.gt_depth, equal_nan=True) and np.array_equal(a.left, b.left)
    # the command: --instruments gives the topic (compressed bags too); without it there is none
    args = ["sim", "--frames", "2", "--width", "64", "--height", "48", "--quiet"]
    assert main([*args, "-o", str(tmp_path / "i"), "--instruments", "1", "--compress"]) == 0
    assert all(f.gt_instrument_mask is not None for f in read_sequence(tmp_path / "i"))
    assert main([*args, "-o", str(tmp_path / "n")]) == 0
    assert not sequence_info(tmp_path / "n").has_gt_instrument_mask
    assert all(f.gt_instrument_mask is None for f in read_sequence(tmp_path / "n"))
    with pytest.raises(SystemExit) as e:
        main([*args, "-o", str(tmp_path / "x"), "--instruments", "4"])
    assert e.value.code == 2
