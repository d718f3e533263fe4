"""Localization accuracy against exact ground truth on synthetic scenes: a map from one motion, queries from
the other motions with photometric changes (gain 0.7-1.3, gamma 0.8-1.2, blur <= 1.2 px); no false success on
queries of another scene; retrieval alone."""
from __future__ import annotations

import numpy as np
import pytest

from lapnav.geometry import inv_T, rotation_angle
from lapnav.localization import Localizer
from lapnav.localization.reference_map import map_from_ground_truth
from lapnav.mapdir import write_map
from lapnav.metrics.localization import localization_errors

import test_localization_scene as S

SEED = 1


@pytest.fixture(scope="module")
def scene_map(tmp_path_factory):
    scene = S.Scene(SEED)
    cam, frames = S.sequence("loop", 40, SEED, scene=scene)
    m = map_from_ground_truth(cam, frames)
    path = write_map(tmp_path_factory.mktemp("locacc") / "map", m)
    return Localizer.load(path), m, scene


@pytest.fixture(scope="module")
def queries(scene_map):
    _loc, _m, scene = scene_map
    rng = np.random.default_rng(11)
    out = []
    for motion in ("zoom_in", "zoom_out", "follow", "random"):
        _cam, fr = S.sequence(motion, 6, SEED, scene=scene, photometric_rng=rng)
        out += fr
    return out


def test_recall_on_other_motions_with_photometric_changes(scene_map, queries):
    loc, m, _ = scene_map
    res = [loc.localize(f.left) for f in queries]
    est = [r.T_map_cam if r.success else None for r in res]
    e = localization_errors(est, np.stack([f.gt_pose for f in queries]), m.T_world_map)
    assert e["recall_2mm_1.5deg"] >= 0.95, e
    # a reported success is never a wrong pose
    for r, t, q in zip(res, e["trans_err_mm"], e["rot_err_deg"]):
        if r.success:
            assert t < 2.0 and q < 1.5, (t, q, r.message)
            assert r.num_inliers >= loc.cfg.min_inliers and len(r.retrieved) == loc.cfg.retrieval_n
            assert set(r.cluster) <= set(r.retrieved)
    assert e["trans_err_mm_median"] < 0.5


def test_retrieval_top5_contains_a_nearby_frame(scene_map, queries):
    loc, m, _ = scene_map
    T_map_world = inv_T(m.T_world_map)
    hits = 0
    for f in queries:
        T = T_map_world @ f.gt_pose
        idx, _ = loc.retriever.query(loc.descriptor.describe_one(f.left), 5)
        P = loc.db.poses[idx]
        d = np.linalg.norm(P[:, :3, 3] - T[:3, 3], axis=1)
        a = np.degrees([rotation_angle(p[:3, :3].T @ T[:3, :3]) for p in P])
        hits += bool(np.any((d < 0.005) & (a < 10)))
    assert hits / len(queries) >= 0.95


def test_no_false_success_on_another_scene(scene_map):
    loc, _m, _ = scene_map
    rng = np.random.default_rng(12)
    _cam, other = S.sequence("random", 10, SEED + 1, photometric_rng=rng)
    res = [loc.localize(f.left) for f in other]
    assert not any(r.success for r in res), [r.message for r in res if r.success]
    assert all(r.message.startswith("not localized") for r in res)
