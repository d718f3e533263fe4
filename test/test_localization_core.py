"""Localization building blocks: params file, co-visibility clusters, retrieval, PnP, database round trip and
version checks, corrupt maps, bad requests (never an exception)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import yaml

from helpers import tissue as S
from lapnav.config import PARAMS_DIR, load_config
from lapnav.errors import InputError, MapFormatError
from lapnav.geometry import exp_se3, inv_T, make_T
from lapnav.localization import LocalizationConfig, Localizer, build_database, load_database, map_finalizer
from lapnav.localization.covisibility import cluster_frames, covisibility_matrix, voxel_ids
from lapnav.localization.database import DB_DIR, database_status, visible_points
from lapnav.localization.descriptor import StudentDescriptor
from lapnav.localization.pnp import solve_pnp, verify_pose
from lapnav.localization.reference_map import map_from_ground_truth
from lapnav.localization.retrieval import Retriever
from lapnav.mapdir import write_map
from lapnav.metrics.localization import view_overlap


def test_params_file_matches_config():
    doc = yaml.safe_load((PARAMS_DIR / "localization.yaml").read_text())
    keys = set(doc["/**/localization_node"]["ros__parameters"])
    from lapnav_ros.node_params import LocalizationNodeConfig, load_stage_config  # the node's own share the file

    fields = {f.name for f in dataclasses.fields(LocalizationConfig)} | {
        f.name for f in dataclasses.fields(LocalizationNodeConfig)
    }
    assert keys == fields
    cfg = load_stage_config("localization_node")
    assert cfg == LocalizationConfig()  # the file documents the defaults
    text = (PARAMS_DIR / "localization.yaml").read_text().splitlines()
    for k in keys:
        line = next(t for t in text if t.strip().startswith(k + ":"))
        assert "#" in line, f"{k} lacks a comment"
    with pytest.raises(InputError, match="map_dir"):  # without the node's keys, a node key is unknown
        load_config(LocalizationConfig, "localization.yaml", "localization_node")


def test_clusters_by_covisibility():
    # frames 0,1,2 see voxels 0..9; 3,4 see 100..109; 5 sees one voxel of both groups
    vis = [
        np.arange(10),
        np.arange(2, 12),
        np.arange(5, 15),
        np.arange(100, 110),
        np.arange(102, 112),
        np.array([0, 100]),
    ]
    C = covisibility_matrix(vis, 120)
    assert C[0, 1] == 8 and C[0, 3] == 0 and C[3, 4] == 8 and C[5, 5] == 2
    cl = cluster_frames([3, 0, 5, 1, 4, 2], C, min_shared=3)
    assert cl == [[0, 1, 2], [3, 4], [5]]
    cl = cluster_frames([3, 4, 0], C, min_shared=3)  # equal-size groups keep retrieval order
    assert cl == [[3, 4], [0]]
    ids = voxel_ids(np.array([[0.0001, 0, 0], [0.0009, 0, 0], [0.0031, 0, 0]]), 0.002)
    assert ids[0] == ids[1] != ids[2]


def test_retrieval_exact_knn():
    rng = np.random.default_rng(0)
    db = rng.standard_normal((50, 16)).astype(np.float32)
    q = db[17] + 0.01 * rng.standard_normal(16)
    idx, d = Retriever(db).query(q, 5)
    assert idx[0] == 17 and len(idx) == 5 and np.all(np.diff(d) >= 0)
    brute = np.argsort(np.linalg.norm(db - q, axis=1))[:5]
    assert list(idx) == list(brute)
    assert len(Retriever(db).query(q, 500)[0]) == 50
    # a large database (bfloat16 shortlist, exact float32 re-score): the exact k-NN for distinct frames; among
    # frames tied within bfloat16 rounding, exact distances of frames as near as the true nearest
    big = rng.standard_normal((300, 16, 64)).astype(np.float32)
    big /= np.linalg.norm(big, axis=2, keepdims=True)
    tied = big.copy()
    tied[1:40] = tied[0] + 1e-3 * rng.standard_normal((39, 16, 64))  # 40 near-identical frames
    tied /= np.linalg.norm(tied, axis=2, keepdims=True)
    for data, exact in ((big, True), (tied, False)):
        r = Retriever(data)
        assert r.shortlists
        for k in range(10):
            q = data[k * 7, k] + 0.02 * rng.standard_normal(64).astype(np.float32)
            idx, d = r.query(q, 5)
            full = np.sqrt(((data - q) ** 2).sum(2)).min(1)
            assert np.allclose(d, full[idx], atol=1e-5) and np.all(np.diff(d) >= 0)
            if exact:
                assert list(idx) == list(np.argsort(full, kind="stable")[:5])
            else:
                assert np.all(d <= np.sort(full)[:5] + 0.01)


def test_view_overlap_of_a_plane():
    """A camera 50 mm above the plane z = 0, looking down; the overlap of other cameras with its view."""
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 255.5], [0, 0, 1]])
    down = make_T(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.05]))  # optical axis -z
    u, v = np.meshgrid(np.arange(0, 640, 8) + 0.5, np.arange(0, 512, 8) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    pts = (down[:3, :3] @ (rays * 0.05).T).T + down[:3, 3]  # its view of the plane
    assert np.allclose(pts[:, 2], 0.0, atol=1e-12)
    half_width = 0.05 * 320 / 500.0  # metres seen right of centre
    cams = [
        down,
        make_T(down[:3, :3], down[:3, 3] + [0, 0, 0.05]),  # twice as far: sees all of it
        make_T(down[:3, :3], down[:3, 3] + [half_width, 0, 0]),  # half a view sideways
        make_T(down[:3, :3], down[:3, 3] + [4 * half_width, 0, 0]),  # two views sideways
        make_T(np.diag([1.0, 1.0, 1.0]), down[:3, 3]),
    ]  # looking away from the plane
    ov = view_overlap(np.vstack([pts, [[np.nan] * 3]]), np.stack(cams), K, 640, 512)
    assert ov[0] == 1.0 and ov[1] == 1.0
    assert abs(ov[2] - 0.5) < 0.02  # shifted by half the view: the half on its side stays in view
    assert ov[3] == 0.0 and ov[4] == 0.0
    assert view_overlap(np.zeros((0, 3)), np.stack(cams), K, 640, 512).tolist() == [0.0] * 5


def test_pnp_recovers_pose_with_outliers():
    rng = np.random.default_rng(1)
    K = np.array([[300.0, 0, 160], [0, 300, 128], [0, 0, 1]])
    T_map_cam = make_T(exp_se3([0.01, -0.005, 0.002, 0.1, -0.05, 0.2])[:3, :3], [0.01, -0.005, 0.002])
    pc = np.stack([rng.uniform(-0.02, 0.02, 300), rng.uniform(-0.015, 0.015, 300), rng.uniform(0.04, 0.07, 300)], 1)
    uv = pc[:, :2] / pc[:, 2:] * 300 + [160, 128] + rng.normal(0, 0.3, (300, 2))
    uv[:90] = rng.uniform(0, 320, (90, 2))  # 30% outliers
    pts = pc @ T_map_cam[:3, :3].T + T_map_cam[:3, 3]
    res = solve_pnp(pts, uv, K)
    assert res.ok and res.num_inliers >= 200
    err = inv_T(res.T_map_cam) @ T_map_cam
    assert np.linalg.norm(err[:3, 3]) < 2e-4
    assert verify_pose(res, T_map_cam[None], 30, 0.25, 1.5, 0.03, 60) == ""
    far = T_map_cam.copy()
    far[:3, 3] += [0.1, 0, 0]
    assert "inconsistent" in verify_pose(res, far[None], 30, 0.25, 1.5, 0.03, 60)
    assert "inliers" in verify_pose(res, T_map_cam[None], 1000, 0.25, 1.5, 0.03, 60)


def test_zbuffer_hides_occluded_points():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    front = np.array([[0.0, 0, 0.05], [0.01, 0, 0.05]], np.float32)
    back = np.array([[0.0, 0, 0.08], [-0.02, 0, 0.08]], np.float32)  # first is behind front[0]
    idx, uv, z = visible_points(np.vstack([front, back]), np.eye(4), K, 100, 100, cell_px=4)
    assert sorted(idx.tolist()) == [0, 1, 3]


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    scene = S.Scene(3)
    cam, frames = S.sequence("loop", 16, 3, scene=scene)
    m = map_from_ground_truth(cam, frames)
    # published with its database (default configuration), as fusion_node and run-bag do
    path = write_map(tmp_path_factory.mktemp("loc") / "map", m, finalize=map_finalizer())
    return path, scene, cam, frames


def test_database_round_trip_and_versioning(small_map, tmp_path):
    src, _scene, cam, frames = small_map
    path = tmp_path / "map"
    shutil.copytree(src, path)
    shutil.rmtree(path / DB_DIR)
    cfg = LocalizationConfig(retrieval_rotations=2, features="orb")  # cheap to build
    desc = StudentDescriptor.load()
    assert database_status(path, cfg, desc.checksum) == "missing"
    out = build_database(path, cfg, desc)
    assert database_status(path, cfg, desc.checksum) == "ok"
    mtime = (out / "database.npz").stat().st_mtime_ns
    build_database(path, cfg, desc)  # idempotent: kept
    assert (out / "database.npz").stat().st_mtime_ns == mtime
    db = load_database(path)
    assert db.num_frames == len(frames) and db.global_desc.shape == (len(frames), cfg.retrieval_rotations, desc.dim)
    assert np.all(np.diff(db.kp_offsets) > 100)
    # stored 3D points reproject onto their keypoints in their frame (map-from-GT: exact up to voxel size)
    for i in (0, len(frames) - 1):
        s = db.frame(i)
        T = inv_T(db.poses[i])
        pc = db.kp_xyz[s] @ T[:3, :3].T + T[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        assert np.median(np.linalg.norm(uv - db.kp_xy[s], axis=1)) < 0.3
    # other parameters or another database version -> outdated, and Localizer.load rebuilds
    assert database_status(path, dataclasses.replace(cfg, num_features=500), desc.checksum) == "outdated"
    meta = json.loads((out / "meta.json").read_text())
    meta["version"] = 999
    (out / "meta.json").write_text(json.dumps(meta))
    assert database_status(path, cfg, desc.checksum) == "outdated"
    with pytest.raises(MapFormatError, match="version"):
        load_database(path)
    loc = Localizer.load(path, cfg, desc)
    assert loc.db.meta["version"] != 999
    # a changed map makes the database outdated
    (path / "keyframes" / "poses.txt").write_text((path / "keyframes" / "poses.txt").read_text() + "\n")
    assert database_status(path, cfg, desc.checksum) == "outdated"
    # a truncated npz is corrupt for load_database
    (out / "database.npz").write_bytes(b"garbage")
    with pytest.raises(MapFormatError):
        load_database(path)


def test_database_cache_gives_the_same_database(small_map, tmp_path):
    """fusion_node's autosaves reuse the keyframe images' features and global descriptors (ImageDescriptions): the
    database is the same as one built from nothing, a changed image or another setting is computed again, and the
    cache holds the latest build's keyframes only."""
    from lapnav.localization.database import ImageDescriptions, compute_database
    from lapnav.mapdir import read_map

    src = small_map[0]
    cfg = LocalizationConfig(retrieval_rotations=2, features="orb")  # cheap to build
    desc = StudentDescriptor.load()
    cache = ImageDescriptions()
    plain, _ = compute_database(src, cfg, desc)
    filled, _ = compute_database(src, cfg, desc, cache=cache)
    assert len(cache._entries) == len(read_map(src).keyframes)
    calls = []
    extract = cache.get
    cache.get = lambda k: calls.append(extract(k)) or calls[-1]
    again, _ = compute_database(src, cfg, desc, cache=cache)
    assert calls and all(c is not None for c in calls)  # every keyframe came from the cache
    for k in plain:
        assert np.array_equal(plain[k], filled[k]) and np.array_equal(plain[k], again[k]), k
    # one keyframe image changed (a map with fewer keyframes, one of them altered): computed again, the rest kept
    m = read_map(src)
    m.keyframes = m.keyframes[:5]
    m.keyframes[2].image = np.ascontiguousarray(m.keyframes[2].image[:, ::-1])
    path = write_map(tmp_path / "map", m)
    calls.clear()
    changed, _ = compute_database(path, cfg, desc, cache=cache)
    assert [c is None for c in calls] == [False, False, True, False, False]
    fresh, _ = compute_database(path, cfg, desc)
    for k in fresh:
        assert np.array_equal(fresh[k], changed[k]), k
    assert len(cache._entries) == 5
    # other settings: nothing reused
    calls.clear()
    compute_database(path, dataclasses.replace(cfg, num_features=300), desc, cache=cache)
    assert all(c is None for c in calls)


def test_corrupt_or_foreign_map_raises(small_map, tmp_path):
    src = small_map[0]
    with pytest.raises(MapFormatError):
        Localizer.load(tmp_path)  # no manifest
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    mf = json.loads((bad / "manifest.json").read_text())
    mf["format"] = "other-slam"
    (bad / "manifest.json").write_text(json.dumps(mf))
    with pytest.raises(MapFormatError, match="foreign"):
        Localizer.load(bad)
    trunc = tmp_path / "trunc"
    shutil.copytree(src, trunc)
    shutil.rmtree(trunc / DB_DIR, ignore_errors=True)
    (trunc / "surfels.ply").write_bytes((trunc / "surfels.ply").read_bytes()[:500])
    with pytest.raises(MapFormatError):
        Localizer.load(trunc)


def test_bad_requests_answer_without_exception(small_map):
    path, scene, cam, frames = small_map
    loc = Localizer.load(path)
    good = frames[5].left
    for bad, what in (
        (np.zeros((0, 0, 3), np.uint8), "empty"),
        (good[:100], "100"),
        (good.astype(np.float32), "dtype"),
        (np.zeros((256, 320, 5), np.uint8), "shape"),
        ("not an image", "type"),
        (None, "type"),
    ):
        r = loc.localize(bad)
        assert not r.success and r.T_map_cam is None and what in r.message, (what, r.message)
    r = loc.localize(good, camera="cam")
    assert not r.success and "camera" in r.message
    r = loc.localize(np.full_like(good, 128))  # featureless
    assert not r.success and r.message
    r = loc.localize(good[..., 0])  # mono works
    assert r.success, r.message
    r = loc.localize(good, camera=cam)  # explicit rectified camera works
    assert r.success, r.message
    err = inv_T(r.T_map_cam) @ (inv_T(frames[0].gt_pose) @ frames[5].gt_pose)
    assert np.linalg.norm(err[:3, 3]) < 1e-3


def test_raw_distorted_query_is_rectified_first(small_map):
    """A query from a camera with lens distortion (D != 0, R != I) is undistorted/rectified with its
    camera_info before localization."""
    import cv2

    from lapnav.camera import CameraModel, StereoCamera

    path, _scene, cam, frames = small_map
    loc = Localizer.load(path)
    K = cam.K
    a = np.radians(1.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    D = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
    raw_cam = StereoCamera(CameraModel(cam.width, cam.height, K, D, R, np.hstack([K, np.zeros((3, 1))])))
    # synthesize the raw image: raw pixel -> rectified pixel (undistort + rectify), sample the rectified image
    v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32)
    rect = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, D, R=R, P=K).reshape(cam.height, cam.width, 2)
    rect_img = frames[7].left
    raw = cv2.remap(rect_img, rect[..., 0], rect[..., 1], cv2.INTER_LINEAR)
    r = loc.localize(raw, camera=raw_cam)
    assert r.success, r.message
    T_gt = inv_T(frames[0].gt_pose) @ frames[7].gt_pose
    assert np.linalg.norm(r.T_map_cam[:3, 3] - T_gt[:3, 3]) < 1e-3
    r_wrong = loc.localize(raw)  # the same raw image taken as rectified: worse or failing
    assert (not r_wrong.success) or r_wrong.num_inliers < r.num_inliers
