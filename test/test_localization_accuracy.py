"""Localization accuracy against the simulator's exact ground truth: a map from one motion (loop) built by
lapnav's own reconstruction (Fusion: estimated poses and fused surfels, fed the simulator's depth), queries
sampled along the other motions (zoom_in, zoom_out, follow, random) with photometric changes (gain 0.7-1.3,
gamma 0.8-1.2, blur <= 1.2 px); no false success on queries of another scene (other seed); retrieval alone.

The loop flies at 67-72 mm; the zooms span 45-110 mm, so their ends see the tissue from up to 1.6x the map's
distance. Recall is checked over all queries and over those within 1.35x of the map's depth (measured with
this map: 18/20 = 0.90 overall, the misses are zoom_in frames at 108 and 94 mm, depth ratios 1.58 and 1.37;
16/16 within range)."""

from __future__ import annotations

import numpy as np
import pytest

from lapnav.fusion import Fusion
from lapnav.fusion.config import FusionConfig
from lapnav.geometry import inv_T
from lapnav.localization import Localizer
from lapnav.localization.database import visible_points
from lapnav.mapdir import write_map
from lapnav.metrics.localization import localization_errors

pytest.importorskip("lapnav.sim")
from helpers import sim_frames  # noqa: E402  (after the skip: it needs lapnav.sim)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # fixture in conftest.py

SEED = 1
W, H = 320, 256
PHOTO = {"gain_range": (0.7, 1.3), "gamma_range": (0.8, 1.2), "blur_sigma_max": 1.2}


def sample_frames(seed, motion, count, frames=60, photometric=True):
    """``count`` frames spread along a ``frames``-long trajectory (only those are rendered)."""
    return sim_frames.sample_frames(seed, motion, count, frames, W, H, **(PHOTO if photometric else {}))


def sample_queries(seed, motion, count, frames=60):
    return [(f.left, f.gt_pose) for f in sample_frames(seed, motion, count, frames)[1]]


@pytest.fixture(scope="module")
def scene_map(tmp_path_factory):
    camera, frames = sample_frames(SEED, "loop", 50, frames=100, photometric=False)  # every 2nd frame
    fusion = Fusion(FusionConfig(), camera)
    for f in frames:
        fusion.process(f.gt_depth, f.left, f.stamp)
    m = fusion.to_map_data()
    traj = fusion.trajectory
    assert len(traj) == len(frames) and len(m.keyframes) >= 10
    m.T_world_map = frames[0].gt_pose @ inv_T(traj[0][1])  # map = the first tracked camera
    path = write_map(tmp_path_factory.mktemp("locacc") / "map", m)
    return Localizer.load(path), m


@pytest.fixture(scope="module")
def queries():
    return [q for mo in ("zoom_in", "zoom_out", "follow", "random") for q in sample_queries(SEED, mo, 5)]


@pytest.fixture(scope="module")
def results(scene_map, queries):
    loc, _m = scene_map
    return [loc.localize(img) for img, _T in queries]


def test_recall_on_other_motions_with_photometric_changes(scene_map, queries, results):
    loc, m = scene_map
    e = localization_errors(
        [r.T_map_cam if r.success else None for r in results], np.stack([T for _img, T in queries]), m.T_world_map
    )
    assert e["recall_2mm_1.5deg"] >= 0.85, (e["recall_2mm_1.5deg"], [r.message for r in results if not r.success])
    # queries seeing the tissue from (about) the mapped distances
    T_map_world, cam = inv_T(m.T_world_map), m.camera
    ratio = np.array(
        [
            np.median(visible_points(m.positions, T_map_world @ T, cam.K, cam.width, cam.height)[2])
            for _img, T in queries
        ]
    ) / np.median(loc.db.frame_depth)
    fair = (ratio <= 1.35) & (ratio >= 1 / 1.35)
    hit = np.array([t is not None and t < 2.0 and q < 1.5 for t, q in zip(e["trans_err_mm"], e["rot_err_deg"])])
    assert fair.sum() >= 14 and hit[fair].mean() >= 0.95, (np.round(ratio, 2), hit)
    for r, t, q in zip(results, e["trans_err_mm"], e["rot_err_deg"]):
        if r.success:  # a reported success is never a wrong pose
            assert t < 2.0 and q < 1.5, (t, q, r.message)
            assert r.num_inliers >= loc.cfg.min_inliers and len(r.retrieved) == loc.cfg.retrieval_n
            assert set(r.cluster) <= set(r.retrieved)
    assert e["trans_err_mm_median"] < 1.0 and e["rot_err_deg_median"] < 0.75


def test_retrieval_finds_covisible_frames(scene_map, queries, results):
    """The retrieved frames see the query's part of the map: the nearest retrieved frame (camera centre, in
    scene depths) is close to the nearest map frame overall."""
    loc, m = scene_map
    T_map_world = inv_T(m.T_world_map)
    good = 0
    for (_img, T), r in zip(queries, results):
        c = (T_map_world @ T)[:3, 3]
        d_all = np.linalg.norm(loc.db.poses[:, :3, 3] - c, axis=1)
        d_ret = d_all[r.retrieved]
        good += d_ret.min() <= d_all.min() + 0.25 * np.median(loc.db.frame_depth)
    assert good / len(queries) >= 0.95


def test_no_false_success_on_another_scene(scene_map):
    loc, _m = scene_map
    other = sample_queries(SEED + 1, "random", 3) + sample_queries(SEED + 2, "follow", 3)
    res = [loc.localize(img) for img, _T in other]
    assert not any(r.success for r in res), [r.message for r in res if r.success]
    assert all(r.message.startswith("not localized") for r in res)


def test_fast_first_pass_then_full_width(scene_map, queries, results):
    """The fine stage describes the query at fast_width first and at feature_max_width only when that fails:
    a single full-width pass (fast_width 0) localizes no query that the two passes miss."""
    from dataclasses import replace

    loc, _m = scene_map
    assert [e.max_width for e in loc.pass_extractors] == [loc.cfg.fast_width, loc.cfg.feature_max_width]
    single = Localizer(loc.db, replace(loc.cfg, fast_width=0), loc.descriptor)
    assert len(single.pass_extractors) == 1
    fast = [r.success and f"at {loc.cfg.fast_width} px" in r.message for r in results]
    assert sum(fast) >= 0.7 * len(results)  # most queries are done by the cheap pass
    for (img, _T), r in zip(queries[::4], results[::4]):
        r1 = single.localize(img)
        assert r.success or not r1.success, r1.message


def test_a_masked_query_takes_no_keypoint_on_the_instrument(scene_map, queries):
    """/localize with instruments in the query: a third of the view shows something else (another scene's
    texture, as an instrument brings features that match nothing in the map); with its mask, the query still
    localizes right and no keypoint comes from the masked part (nor its 4 px margin)."""
    from lapnav.localization.local_features import keypoint_mask

    loc, m = scene_map
    other = sample_queries(SEED + 3, "random", 1)[0][0]
    ok = 0
    for img, T in queries[::4]:
        h, w = img.shape[:2]
        mask = np.zeros((h, w), np.uint8)
        mask[:, : w // 3] = 255
        q = np.where(mask[..., None] > 0, other, img).astype(np.uint8)
        r = loc.localize(q, mask=mask)
        if r.success:
            e = localization_errors([r.T_map_cam], T[None], m.T_world_map)
            assert e["trans_err_mm"][0] < 2.0 and e["rot_err_deg"][0] < 1.5, (e, r.message)
            ok += 1
        for ex in loc.pass_extractors:
            kp = ex.extract(q, keypoint_mask(mask)).keypoints
            assert len(kp) and kp[:, 0].min() >= w // 3 + 4 - 1, kp[:, 0].min()
    assert ok >= len(queries[::4]) - 1
    r = loc.localize(queries[0][0], mask=np.zeros((10, 10), np.uint8))
    assert not r.success and "mask is" in r.message
