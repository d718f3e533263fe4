"""Simulator: exact depth, stereo consistency, motions, one world per seed, bag round trip, CLI."""

from __future__ import annotations

import numpy as np
import pytest

from lapnav.errors import InputError
from lapnav.geometry import is_rigid, make_T
from lapnav.sim import (
    MOTIONS,
    SimConfig,
    cast_rays,
    make_camera,
    make_scene,
    render_frame,
    right_pose,
    simulate,
    steps,
    trajectory,
)
from lapnav.sim.render import cast_image
from lapnav.sim.rig import pixel_grid, ray_directions
from lapnav.sim.sequence import seen_mask_points

SEED = 1


@pytest.fixture(scope="module")
def scene():
    return make_scene(SEED)


def _ref_first_root(scene, T, d_cam, step=2e-5):
    """float64 reference: first sign change of z(t) - h(t) by fine marching, then bisection (slow, few rays)."""
    R, c = T[:3, :3], T[:3, 3]
    d = d_cam.astype(np.float64) @ R.T
    lo = (scene.h_min - c[2]) / d[:, 2]
    hi = (scene.h_max - c[2]) / d[:, 2]
    out = np.full(len(d), np.nan)
    for k in range(len(d)):
        ts = np.arange(lo[k], hi[k] + step, step)
        h, _, _ = scene.sample_height(c[0] + ts * d[k, 0], c[1] + ts * d[k, 1])
        f = c[2] + ts * d[k, 2] - h
        pos = np.nonzero(f >= 0)[0]
        if len(pos) == 0 or pos[0] == 0:
            continue
        a, b = ts[pos[0] - 1], ts[pos[0]]
        for _ in range(60):
            m = 0.5 * (a + b)
            hm, _, _ = scene.sample_height(c[0] + m * d[k, 0], c[1] + m * d[k, 1])
            if c[2] + m * d[k, 2] - hm < 0:
                a = m
            else:
                b = m
        out[k] = 0.5 * (a + b)
    return out


def test_config_validation():
    for bad in (
        dict(motion="spin"),
        dict(frames=0),
        dict(width=4),
        dict(gain_range=(1.3, 0.7)),
        dict(gamma_range=(0.8,)),
        dict(blur_sigma_max=-1),
        dict(photometric="sometimes"),
        dict(fps=0),
    ):
        with pytest.raises(InputError):
            SimConfig(**bad)
    cfg = SimConfig(width=1280, height=1024)
    assert cfg.focal == pytest.approx(1070.0)
    cam = make_camera(SimConfig(width=640, height=512, baseline=0.0042))
    assert cam.fx == pytest.approx(535.0) and cam.baseline == pytest.approx(0.0042)
    assert cam.is_rectified and cam.right.P[0, 3] == pytest.approx(-535.0 * 0.0042)


def test_depth_is_exact_ray_surface_distance(scene):
    cfg = SimConfig(width=160, height=128, frames=30, motion="random", seed=SEED, noise_sigma=0)
    cam = make_camera(cfg)
    T = trajectory(cfg)[17]
    _, _, depth = render_frame(scene, cam, T, cfg, 17)
    assert np.isfinite(depth).all()
    rng = np.random.default_rng(0)
    u = rng.integers(0, cfg.width, 60)
    v = rng.integers(0, cfg.height, 60)
    ref = _ref_first_root(scene, T, ray_directions(cam.K, u.astype(np.float32), v.astype(np.float32)))
    assert np.isfinite(ref).all()
    err = np.abs(depth[v, u] - ref)
    assert err.max() < 1e-6, err.max()
    # the points are on the surface: z equals the height field at (x, y)
    t, pts = cast_image(scene, cam.K, T, cfg.width, cfg.height)
    h, _, _ = scene.sample_height(pts[:, 0].astype(np.float64), pts[:, 1].astype(np.float64))
    assert np.abs(pts[:, 2] - h).max() < 1e-6
    assert np.allclose(t.reshape(depth.shape), depth)


def test_grazing_rays_find_the_first_intersection(scene):
    """A strongly tilted view (rays up to ~75 deg from the surface normal) exercises the marching path."""
    cam = make_camera(SimConfig(width=96, height=64))
    from scipy.spatial.transform import Rotation

    T = make_T(Rotation.from_rotvec([np.deg2rad(42), 0, 0]).as_matrix(), [0.0, 0.03, -0.03])
    u, v = pixel_grid(96, 64)
    d = ray_directions(cam.K, u[::8, ::8].ravel(), v[::8, ::8].ravel())
    t, _ = cast_rays(scene, T, d)
    tan = np.linalg.norm((d @ T[:3, :3].T)[:, :2], axis=1) / (d @ T[:3, :3].T)[:, 2]
    assert (tan * scene.max_slope >= 0.98).any()  # some rays need the first-root search
    ref = _ref_first_root(scene, T, d)
    both = np.isfinite(ref) & np.isfinite(t)
    assert both.mean() > 0.8
    assert np.array_equal(np.isfinite(ref), np.isfinite(t))
    assert np.abs(t[both] - ref[both]).max() < 1e-6


def test_stereo_consistency_exact_and_in_images(scene):
    cfg = SimConfig(
        width=192, height=160, frames=20, motion="follow", seed=SEED, noise_sigma=0.0, specular=0.0, vignetting=0.0
    )
    cam = make_camera(cfg)
    T = trajectory(cfg)[9]
    left, right, depth = render_frame(scene, cam, T, cfg, 9)
    fB = cam.fx * cam.baseline
    # exact: the right ray through x - f*B/Z meets the surface at the same world point as the left pixel
    rng = np.random.default_rng(1)
    u = rng.uniform(20, cfg.width - 1, 300).astype(np.float32)
    v = rng.uniform(0, cfg.height - 1, 300).astype(np.float32)
    tl, pl = cast_rays(scene, T, ray_directions(cam.K, u, v))
    tr, pr = cast_rays(scene, right_pose(T, cam.baseline), ray_directions(cam.K, u - fB / tl, v))
    ok = np.isfinite(tl) & (u - fB / tl >= 0)
    assert ok.mean() > 0.9
    assert np.abs(pl[ok] - pr[ok]).max() < 2e-6
    assert np.abs(tl[ok] - tr[ok]).max() < 2e-6  # same depth in both rectified views
    # images: left pixel colour == right image at x - f*B/Z (bilinear), away from the left border
    import cv2

    uu, vv = pixel_grid(cfg.width, cfg.height)
    disp = fB / depth

    def diff(shift):
        warped = cv2.remap(
            right, uu - disp + shift, vv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        m = (uu - disp - abs(shift) > 1)[..., None].repeat(3, -1)
        return np.abs(warped.astype(float) - left.astype(float))[m]

    d0 = diff(0.0)
    assert np.median(d0) <= 1.0 and np.percentile(d0, 95) <= 5.0, (np.median(d0), np.percentile(d0, 95))
    assert np.median(diff(1.5)) > 2 * max(np.median(d0), 0.5)  # a wrong disparity is visible


def test_specular_is_view_dependent_and_diffuse_is_not(scene):
    cfg = SimConfig(width=192, height=160, frames=20, motion="zoom_in", seed=SEED, noise_sigma=0.0, vignetting=0.0)
    cam = make_camera(cfg)
    T = trajectory(cfg)[15]
    left, right, depth = render_frame(scene, cam, T, cfg, 15)
    matte = SimConfig(**{**cfg.__dict__, "specular": 0.0})
    lm, rm, _ = render_frame(scene, cam, T, matte, 15)
    hl = left.astype(int).sum(-1) - lm.astype(int).sum(-1)
    hr = right.astype(int).sum(-1) - rm.astype(int).sum(-1)
    assert (hl > 30).mean() > 0.001 and (hr > 30).mean() > 0.001  # highlights exist in both views
    # highlight pixels in the left do not map onto highlight pixels in the right at the true disparity
    vv, uu = np.nonzero(hl > 60)
    ur = np.round(uu - cam.fx * cam.baseline / depth[vv, uu]).astype(int)
    keep = ur >= 0
    assert (hr[vv[keep], ur[keep]] > 60).mean() < 0.9


def test_poses_rigid_steps_bounded_tissue_fills_view(scene):
    for motion in MOTIONS:
        cfg = SimConfig(width=64, height=52, frames=60, motion=motion, seed=SEED)
        P = trajectory(cfg)
        assert P.shape == (60, 4, 4)
        assert all(is_rigid(T) for T in P)
        dt, ang = steps(P)
        assert dt.max() <= cfg.max_step_m + 1e-9, motion
        assert np.rad2deg(ang.max()) <= cfg.max_step_deg + 1e-9, motion
        if motion == "still":  # the follow flight's middle pose, held
            assert dt.max() == 0 and np.array_equal(
                P[0], trajectory(SimConfig(**{**cfg.__dict__, "motion": "follow"}))[30]
            )
        else:
            assert dt.max() > 1e-4, motion  # it does move
        cam = make_camera(cfg)
        for T in P[::6]:
            t, _ = cast_image(scene, cam.K, T, cfg.width, cfg.height, coarse=1)
            assert np.isfinite(t).all(), motion  # tissue fills the view
            centre = float(np.median(t))
            assert 0.035 < centre < 0.125, (motion, centre)
            assert np.rad2deg(np.arccos(T[2, 2])) < 15  # looking at the tissue
    a = trajectory(SimConfig(frames=40, motion="zoom_in", seed=SEED))
    b = trajectory(SimConfig(frames=40, motion="zoom_out", seed=SEED))
    za = [np.linalg.norm(T[:3, 3]) for T in a]
    zb = [np.linalg.norm(T[:3, 3]) for T in b]
    assert za[-1] < za[0] - 0.02 and zb[-1] > zb[0] + 0.02
    loop = trajectory(SimConfig(frames=80, motion="loop", seed=SEED))
    far = max(np.linalg.norm(T[:2, 3] - loop[0][:2, 3]) for T in loop)
    assert far > 0.02 and np.linalg.norm(loop[-1][:3, 3] - loop[0][:3, 3]) < 0.1 * far


def test_same_seed_same_world_different_seed_differs(scene):
    cfg_f = SimConfig(width=96, height=80, frames=30, motion="follow", seed=SEED)
    cfg_z = SimConfig(width=96, height=80, frames=30, motion="zoom_in", seed=SEED)
    cam = make_camera(cfg_f)
    gf = seen_mask_points(scene, cam, trajectory(cfg_f), 0.001)
    gz = seen_mask_points(scene, cam, trajectory(cfg_z), 0.001)
    key = lambda g: {tuple(np.round(p[:2] * 1e4).astype(int)): p[2] for p in g}  # noqa: E731
    kf, kz = key(gf), key(gz)
    common = set(kf) & set(kz)
    assert len(common) > 0.3 * min(len(kf), len(kz))  # both look at the same tissue
    assert all(kf[k] == kz[k] for k in common)  # ... of the same surface
    # a depth rendered in the follow flight equals the cast of the zoom flight's scene at that pose
    T = trajectory(cfg_f)[5]
    _, _, d1 = render_frame(scene, cam, T, cfg_f, 5)
    _, _, d2 = render_frame(make_scene(SEED), cam, T, cfg_z, 0)
    assert np.array_equal(d1, d2, equal_nan=True)
    other = make_scene(SEED + 1)
    assert not np.allclose(other.height, scene.height)
    _, _, d3 = render_frame(other, cam, T, cfg_f, 5)
    assert np.nanmax(np.abs(d3 - d1)) > 1e-3
    # trajectories depend on the motion and the seed
    assert not np.allclose(trajectory(cfg_f), trajectory(SimConfig(**{**cfg_f.__dict__, "seed": SEED + 1})))


def test_photometric_variation_and_noise(scene):
    base = SimConfig(width=96, height=80, frames=6, motion="follow", seed=SEED, noise_sigma=0.0, vignetting=0.0)
    cam = make_camera(base)
    T = trajectory(base)[2]
    l0, r0, _ = render_frame(scene, cam, T, base, 2)
    dim = SimConfig(**{**base.__dict__, "gain_range": (0.7, 0.7)})
    l1, _, _ = render_frame(scene, cam, T, dim, 2)
    ok = l0 < 250
    assert np.abs(l1[ok].astype(float) - 0.7 * l0[ok]).max() <= 1.0
    gam = SimConfig(**{**base.__dict__, "gamma_range": (1.2, 1.2)})
    l2, _, _ = render_frame(scene, cam, T, gam, 2)
    expect = 255 * (l0 / 255.0) ** 1.2
    assert np.abs(l2.astype(float) - expect).max() <= 1.5
    blur = SimConfig(**{**base.__dict__, "blur_sigma_max": 1.2, "photometric": "fixed"})
    l3, _, _ = render_frame(scene, cam, T, blur, 2)
    grad = lambda im: np.abs(np.diff(im.astype(float), axis=1)).mean()  # noqa: E731
    assert grad(l3) < grad(l0)
    var = SimConfig(**{**base.__dict__, "gain_range": (0.7, 1.3), "gamma_range": (0.8, 1.2)})
    from lapnav.sim.render import photometric_params

    draws = {photometric_params(var, i) for i in range(5)}
    assert len(draws) == 5 and all(0.7 <= g <= 1.3 and 0.8 <= y <= 1.2 for g, y, _ in draws)
    fixed = SimConfig(**{**var.__dict__, "photometric": "fixed"})
    assert len({photometric_params(fixed, i) for i in range(5)}) == 1
    noisy = SimConfig(**{**base.__dict__, "noise_sigma": 2.0})
    ln, rn, _ = render_frame(scene, cam, T, noisy, 2)
    sd = (ln.astype(float) - l0)[(l0 > 10) & (l0 < 245)].std()
    assert 1.5 < sd < 2.5
    assert not np.array_equal(ln, render_frame(scene, cam, T, noisy, 3)[0])  # noise differs per frame


def test_simulate_sequence_and_cloud():
    seq = simulate(SimConfig(width=80, height=64, frames=5, motion="loop", seed=SEED))
    assert len(seq.frames) == 5 and seq.camera.width == 80
    for i, fr in enumerate(seq.frames):
        assert fr.left.shape == (64, 80, 3) and fr.left.dtype == np.uint8 and fr.right.shape == (64, 80, 3)
        assert fr.gt_depth.dtype == np.float32 and np.isfinite(fr.gt_depth).all()
        assert fr.index == i and fr.stamp == pytest.approx(1.0 + i / 15.0)
        assert np.array_equal(fr.gt_pose, seq.poses[i])
    g = seq.gt_points
    assert g.dtype == np.float32 and g.shape[1] == 3 and len(g) > 1000
    h, _, _ = seq.scene.sample_height(g[:, 0].astype(np.float64), g[:, 1].astype(np.float64))
    assert np.abs(g[:, 2] - h).max() < 1e-7  # exactly on the surface
    # every pixel's surface point lies within the cloud's extent, and spacing is ~cfg.gt_spacing
    fr = seq.frames[2]
    T = fr.gt_pose
    K = seq.camera.K
    u, v = pixel_grid(80, 64)
    pts_cam = ray_directions(K, u, v).reshape(-1, 3) * fr.gt_depth.reshape(-1, 1)
    pts = pts_cam @ T[:3, :3].T + T[:3, 3]
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(g).query(pts)
    assert np.percentile(dist, 99) < 0.0006


@pytest.mark.ros
def test_bag_round_trip_is_exact(tmp_path):
    from lapnav_ros.sequence import read_sequence, sequence_info, write_sequence_bag

    seq = simulate(SimConfig(width=64, height=48, frames=4, motion="random", seed=SEED))
    out = tmp_path / "bag"
    write_sequence_bag(out, seq.camera, seq.frames, seq.gt_points)
    info = sequence_info(out)
    assert info.num_frames == 4 and info.has_gt_pose and info.has_gt_depth and not info.missing
    assert np.array_equal(info.gt_points, seq.gt_points)
    assert np.allclose(info.camera.K, seq.camera.K) and info.camera.baseline == pytest.approx(seq.camera.baseline)
    frames = list(read_sequence(out))
    assert len(frames) == 4
    for a, b in zip(seq.frames, frames):
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
        assert np.array_equal(a.gt_depth, b.gt_depth, equal_nan=True)
        assert np.allclose(a.gt_pose, b.gt_pose, atol=1e-12)
        assert b.stamp == pytest.approx(a.stamp, abs=1e-9)


@pytest.mark.ros
def test_cli_writes_bag_and_rejects_bad_input(tmp_path, capsys):
    from lapnav_ros.cli.main import main
    from lapnav_ros.sequence import read_sequence

    out = tmp_path / "sim"
    assert (
        main(
            [
                "sim",
                "-o",
                str(out),
                "--frames",
                "3",
                "--width",
                "64",
                "--height",
                "48",
                "--seed",
                str(SEED),
                "--motion",
                "zoom_out",
                "--gain-range",
                "0.8",
                "1.2",
                "--blur-max",
                "0.5",
                "--compress",
            ]
        )
        == 0
    )
    frames = list(read_sequence(out))
    assert len(frames) == 3 and frames[0].left.shape == (48, 64, 3) and frames[0].gt_depth is not None
    assert "wrote" in capsys.readouterr().out
    assert main(["sim", "-o", str(out), "--frames", "2", "--width", "64", "--height", "48", "--seed", "1"]) == 2
    assert (
        main(["sim", "-o", str(out), "--frames", "2", "--width", "64", "--height", "48", "--seed", "1", "--overwrite"])
        == 0
    )
    a_file = tmp_path / "notabag.txt"
    a_file.write_text("keep me")
    assert main(["sim", "-o", str(a_file), "--frames", "2", "--overwrite"]) == 2
    assert a_file.read_text() == "keep me"
    assert main(["sim", "-o", str(tmp_path / "x"), "--frames", "0"]) == 2
    assert main(["sim", "-o", str(tmp_path / "x"), "--gain-range", "1.3", "0.7"]) == 2
    assert main(["sim", "-o", str(tmp_path / "x"), "--width", "8"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as e:
        main(["sim", "-o", str(tmp_path / "x"), "--motion", "spin"])
    assert e.value.code == 2


@pytest.mark.ros
def test_shipped_sample_bag_is_what_its_command_makes():
    """bags/sample_sim holds the documented command's output (checked on its first and last frames)."""
    from pathlib import Path

    from lapnav_ros.sequence import read_sequence, sequence_info

    bag = Path(__file__).resolve().parent.parent / "bags" / "sample_sim"
    info = sequence_info(bag)
    assert info.num_frames == 20 and not info.missing and info.camera.width == 320
    cfg = SimConfig(width=320, height=256, frames=20, motion="follow", seed=0)
    poses = trajectory(cfg)
    cam = make_camera(cfg)
    frames = list(read_sequence(bag))
    for i in (0, 19):
        left, right, depth = render_frame(make_scene(0), cam, poses[i], cfg, i)
        assert np.array_equal(frames[i].left, left) and np.array_equal(frames[i].right, right)
        assert np.array_equal(frames[i].gt_depth, depth, equal_nan=True)
        assert np.allclose(frames[i].gt_pose, poses[i], atol=1e-12)
    assert np.array_equal(info.gt_points, seen_mask_points(make_scene(0), cam, poses, cfg.gt_spacing))
