"""Whole-procedure operation (issue 14 item 3): the active/inactive surfel window bounds what is rendered and fused
into, a revisit re-activates the inactive surface instead of duplicating it, and keyframes do not grow on a revisit.
Scored against the simulator's exact surface and poses."""

import numpy as np
import pytest
import torch

from lapnav.fusion import Fusion, FusionConfig
from lapnav.fusion.kernels import pick_kernels
from lapnav.fusion.keyframes import KeyframeSelector
from lapnav.fusion.surfel_map import NUM_FLOAT, SurfelMap
from lapnav.metrics import reconstruction_errors, trajectory_errors
from lapnav.sim import SimConfig
from lapnav.sim.sequence import iter_frames, prepare

P = 120  # frames of one loop (out and back); the flight flies it twice
WINDOW = 30  # frames: far shorter than a pass, so the ends of the loop go inactive and are revisited


@pytest.fixture(scope="module")
def flight():
    # a narrow view (focal x2.3) so that the loop's ends leave it for longer than the window
    cfg = SimConfig(width=160, height=128, frames=P + 1, motion="loop", seed=2, focal_1280=2500.0)
    scene, camera, poses, gt = prepare(cfg)
    poses = np.concatenate([poses[:P]] * 2)  # the loop ends where it starts: fly it again
    return camera, list(iter_frames(cfg, scene, camera, poses)), poses, gt


def score(fusion, est, poses, gt):
    tr = trajectory_errors(est, poses)
    pts = fusion.surfel_arrays(fusion.cfg.confidence_stable)["positions"]
    return tr["ate_mm"], reconstruction_errors(pts, gt, np.asarray(tr["T_world_map"]))


def test_revisit_reactivates_instead_of_duplicating(flight):
    camera, frames, poses, gt = flight
    fusion = Fusion(FusionConfig(active_window=WINDOW), camera)
    est, reactivated, archived_seen = [], 0, False
    for i, fr in enumerate(frames):
        r = fusion.process(fr.gt_depth, fr.left, fr.stamp)
        assert r.tracked, f"frame {i}: {r.status}"
        est.append(r.T_map_cam)
        reactivated += r.reactivated
        archived_seen |= r.active_surfels < r.num_surfels
        if i + 1 == P:
            one_pass = fusion.num_surfels
            kf_one = len(fusion.keyframes.keyframes)
            reloc_one = len(fusion.reloc_db)
            ate1, rec1 = score(fusion, est, poses[:P], gt)
    s = fusion.surfels
    assert archived_seen and s.active_start > 0 and s.num_active < fusion.num_surfels  # the window is in use
    # what the model prediction renders is the working set only (the archive is never splatted)
    index = fusion.model.render_index(est[-1])
    assert index.max() >= 0 and index[index >= 0].min() >= s.active_start
    # the second pass revisits inactive surface: fused into, not duplicated (without re-activation: ~1.5x)
    assert reactivated > 0.3 * one_pass
    assert fusion.num_surfels <= 1.3 * one_pass, (one_pass, fusion.num_surfels)
    ate2, rec2 = score(fusion, est, poses, gt)
    assert ate2 < 0.3 and rec2["rmse_mm"] <= rec1["rmse_mm"] + 0.05 and rec2["outlier_ratio_2mm"] <= 0.01, (
        ate1,
        ate2,
        rec1["rmse_mm"],
        rec2["rmse_mm"],
        rec2["outlier_ratio_2mm"],
    )
    # keyframes (map and relocalization) grow with the area seen, not with time
    assert len(fusion.keyframes.keyframes) <= 1.1 * kf_one + 1 and len(fusion.reloc_db) <= 1.1 * reloc_one + 1
    # live surfels: exported without dead archive rows, each once
    a = fusion.surfel_arrays()
    assert (
        len(a["positions"])
        == fusion.num_surfels
        == fusion.to_map_data().num_surfels + int((a["confidence"] < fusion.cfg.confidence_stable).sum())
    )


def _surfels(n, frame, rng):
    attrs = torch.zeros((NUM_FLOAT, n))
    attrs[:3] = torch.as_tensor(rng.uniform(-0.01, 0.01, (3, n)), dtype=torch.float32)
    attrs[5] = 1.0
    attrs[10] = 10.0  # stable
    return attrs, torch.full((2, n), frame, dtype=torch.int64)


def test_surfel_map_archive_bookkeeping():
    rng = np.random.default_rng(0)
    m = SurfelMap(capacity=16)
    for frame in range(10):  # 100 surfels per frame, positions shifting along x
        a, fr = _surfels(100, frame, rng)
        a[0] += 0.02 * frame
        m.append(a, fr)
    pos0 = m.positions.T.numpy().copy()
    removed, archived = m.window_pass(frame=11, confidence_stable=5.0, unstable_window=20, active_window=5)
    assert (removed, archived) == (0, 600) and m.active_start == 600 and m.num_active == 400
    assert np.array_equal(m.positions.T.numpy(), pos0)  # frames 0..5 were first: order kept
    # the archive rows near frame 2's surfels come from batches meeting the box, frame 2's among them
    lo, hi = pos0[200:300].min(0), pos0[200:300].max(0)
    rows = m.archive_rows(lo, hi)
    assert set(range(200, 300)) <= set(rows.tolist()) and rows.max() < 600
    assert len(m.archive_rows(lo + 1.0, hi + 1.0)) == 0
    new = m.reactivate(np.arange(200, 300), frame=13)
    assert m.num_surfels == 1000 and len(m) == 1100 and m.num_active == 500
    np.testing.assert_array_equal(m.positions.T.numpy()[new.numpy()], pos0[200:300])
    assert (m.timestamp[new] == 13).all() and (m.created[new] == 2).all()
    assert int(m.live_mask().sum()) == 1000
    m.compact_archive()
    assert len(m) == m.num_surfels == 1000 and m.active_start == 500 and m.num_active == 500
    live = m.positions.T.numpy()
    np.testing.assert_array_equal(np.sort(live, axis=0), np.sort(pos0, axis=0))  # every surfel once
    starts, ends, _, _ = m.batches()
    assert m.num_batches >= 1 and starts[0] == 0 and ends[-1] == m.active_start
    m.clear()
    assert len(m) == m.num_surfels == m.active_start == m.num_batches == 0


def test_compiled_window_pass_matches_torch():
    maps = []
    for compiled in (True, False):
        m = SurfelMap(capacity=8)
        r = np.random.default_rng(1)
        for frame in range(30):
            a, fr = _surfels(50, frame, r)
            a[10] = torch.as_tensor(r.choice([0.0, 1.0, 10.0], 50), dtype=torch.float32)  # removed / unstable
            fr[0] = torch.as_tensor(r.integers(max(0, frame - 20), frame + 1, 50))  # last update
            m.append(a, fr)
            if frame % 5 == 4:
                m.window_pass(frame, 5.0, 8, 6, max_batch=64, partition=pick_kernels(compiled, "cpu").window_partition)
                if frame == 19:
                    m.reactivate(np.nonzero(m.live_mask().numpy()[: m.active_start])[0][::3], frame)
        maps.append(m)
    c, t = maps
    assert c.active_start > 0 and c.num_batches > 1 and c.num_surfels < 1500
    assert (len(c), c.active_start, c.num_surfels) == (len(t), t.active_start, t.num_surfels)
    assert torch.equal(c.attrs, t.attrs) and torch.equal(c.frames, t.frames)
    (cs, _, clo, chi), (ts, _, tlo, thi) = c.batches(), t.batches()
    np.testing.assert_array_equal(cs, ts)
    np.testing.assert_allclose(clo, tlo)
    np.testing.assert_allclose(chi, thi)


def test_keyframes_not_added_on_a_revisit():
    sel = KeyframeSelector(0.001, 0.0175)
    img = np.zeros((4, 4, 3), np.uint8)
    T = np.eye(4)
    for x in np.arange(0, 0.0101, 0.0005):  # out ...
        T[0, 3] = x
        sel.offer(x, T.copy(), img)
    n_out = len(sel.keyframes)
    for x in np.arange(0.01, -0.0001, -0.0005):  # ... and back over the same path
        T[0, 3] = x
        sel.offer(1 + x, T.copy(), img)
    assert n_out >= 5 and len(sel.keyframes) == n_out


def test_torch_path_keeps_the_window_as_the_compiled_one(flight):
    """compiled: false (the path of other devices) renders the working set too and re-activates the same way."""
    camera, frames, poses, gt = flight
    out = {}
    for compiled in (True, False):
        fusion = Fusion(FusionConfig(active_window=10, compiled=compiled), camera)
        res = [fusion.process(fr.gt_depth, fr.left, fr.stamp) for fr in frames[:90]]
        assert all(r.tracked for r in res)
        out[compiled] = (
            fusion.num_surfels,
            sum(r.reactivated for r in res),
            fusion.surfels.active_start,
            trajectory_errors([r.T_map_cam for r in res], poses[:90])["ate_mm"],
        )
    (n1, re1, a1, ate1), (n0, re0, a0, ate0) = out[True], out[False]
    assert a1 > 0 and a0 > 0 and re1 > 0 and re0 > 0
    assert abs(n1 - n0) <= 0.03 * n1 and abs(re1 - re0) <= 0.2 * re1 and max(ate0, ate1) < 0.3, out


def test_a_revisit_a_little_off_adds_no_second_set_of_keyframes():
    """A camera that comes back over the path it mapped with its pose 2 mm off (drift, a relocalization's error)
    adds no keyframes there when the first pass is older than revisit_after (with the fine spacing for every
    keyframe it laid a second set); the first pass keeps the fine spacing; 4 mm off is new ground. A merged
    segment's keyframes on the same path are not added either (absorb)."""
    img = np.zeros((4, 4, 3), np.uint8)

    def flight(sel, offset, t0):
        T = np.eye(4)
        for x in np.arange(0, 0.0101, 0.0005):
            T[0, 3], T[1, 3] = x, offset
            sel.offer(t0 + x * 100, T.copy(), img)  # 1 s per 10 mm
        return len(sel.keyframes)

    fine = KeyframeSelector(0.001, 0.0175)
    sel = KeyframeSelector(0.001, 0.0175, revisit_after=10.0, revisit_scale=3.0)
    n1 = flight(sel, 0.0, 0.0)
    assert n1 == flight(fine, 0.0, 0.0) >= 6  # the first pass as before
    assert flight(sel, 0.002, 60.0) == n1  # back a minute later, 2 mm off: nothing added
    assert flight(fine, 0.002, 60.0) >= 2 * n1 - 1  # (the fine spacing: a second set)
    assert flight(sel, 0.0045, 120.0) >= 2 * n1 - 1  # 4.5 mm off: new ground, keyframes again
    # within revisit_after (the same pass, a slow back-and-forth): the fine spacing
    sweep = KeyframeSelector(0.001, 0.0175, revisit_after=10.0, revisit_scale=3.0)
    a = flight(sweep, 0.0, 0.0)
    assert flight(sweep, 0.002, 2.0) >= 2 * a - 1
    # a merged segment's keyframes along the mapped path (2 mm off) are not added; 4.5 mm off they are
    seg = KeyframeSelector(0.001, 0.0175)
    flight(seg, 0.002, 200.0)
    far = KeyframeSelector(0.001, 0.0175)
    flight(far, 0.0045, 300.0)
    merged = KeyframeSelector(0.001, 0.0175, revisit_after=10.0, revisit_scale=3.0)
    flight(merged, 0.0, 0.0)
    assert merged.absorb(seg.keyframes) == 0 and len(merged.keyframes) == n1
    assert merged.absorb(far.keyframes) == len(far.keyframes)
    stamps = [k.stamp for k in merged.keyframes]
    assert stamps == sorted(stamps) and len(merged.keyframes) == n1 + len(far.keyframes)
