"""Map segments (issue 30 item 4, lapnav.fusion.segments): after a lasting loss over new tissue a new segment
starts instead of a dead end, its poses are accurate in their own frame, a flight back over the first tissue
merges the segments, and a flight without a lasting loss starts none. Scored against the simulator's exact poses
and surface (flights made here: ``segment_flight``, also bench/bench_segments.py's)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from lapnav.fusion import Fusion, FusionConfig, Status
from lapnav.geometry import inv_T

FPS = 15.0
HEIGHT_M = 0.045  # camera height over the tissue (z ~ 0): a ~54 x 43 mm view at 320x256


def _path(waypoints, step: float) -> np.ndarray:
    """(N, 3) positions along the polyline ``waypoints`` (m), ``step`` m apart."""
    pts = [np.asarray(waypoints[0], float)]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts += [a + (b - a) * (i / n) for i in range(1, n + 1)]
    return np.array(pts)


def _poses(pos: np.ndarray, seed: int) -> np.ndarray:
    """Camera poses looking down (+z) at the tissue from ``pos``, with a slow few-degree wobble."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    n = len(pos)
    tau = np.linspace(0, 1, n)
    wob = np.stack(
        [np.deg2rad(a) * np.sin(2 * np.pi * rng.uniform(0.3, 0.8) * tau + rng.uniform(0, 6)) for a in (2, 2, 3)], -1
    )
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(wob).as_matrix()
    T[:, :3, 3] = pos
    return T


FLIGHTS = ("new_tissue", "return", "jump_back", "clean", "blackout")


def segment_flight(
    kind: str,
    seed: int = 0,
    width: int = 320,
    height: int = 256,
    gap_frames: int = 15,
    scene_from: str = "",
    altitude: float = HEIGHT_M,
    lateral: float = 1.0,
):
    """(frames, camera, gt_points) of a flight over the procedural tissue of ``seed`` (stamps at FPS; a gap =
    frames left out, so the stamps jump):

    * ``new_tissue``: over tissue A (x -40 -> -28 mm), a gap of ``gap_frames``, then over tissue B (x +30 -> +48
      mm) that A's views never saw: relocalization cannot succeed there;
    * ``return``: as ``new_tissue`` but over B the camera heads back (x +30 -> -34 mm) over A: the segments can
      be merged;
    * ``jump_back``: as ``new_tissue``, then another gap and back over A (lost in B's segment: relocalized in
      A's, tracking goes on there; B's stays a segment of its own);
    * ``clean``: A to B continuously (no gap, no loss);
    * ``blackout``: ``clean`` with ``gap_frames`` frames left out in the middle of A (the camera comes back over
      the tissue it left: relocalized, no segment).

    ``scene_from``: a keyframe folder's real texture instead (lapnav.sim.keyframe; the third value is then the
    KeyframeScene); ``altitude`` (m above the tissue at z ~ 0) and ``lateral`` (x/y scale of the path) fit a
    flight to it.
    """
    from lapnav.sim import SimConfig
    from lapnav.sim.rig import make_camera
    from lapnav.sim.scene import make_scene
    from lapnav.sim.sequence import iter_frames

    z = -altitude
    a = _path([(-0.040, 0.000, z), (-0.028, 0.004, z)], 0.0008)
    b = _path([(0.030, 0.002, z), (0.048, -0.003, z)], 0.0008)
    if kind == "new_tissue":
        pos, keep_gap = np.vstack([a, np.repeat(a[-1:], gap_frames, 0), b]), (len(a), len(a) + gap_frames)
    elif kind == "return":
        back = _path([(0.030, 0.002, z), (0.010, -0.002, z), (-0.034, 0.003, z)], 0.0009)
        pos, keep_gap = np.vstack([a, np.repeat(a[-1:], gap_frames, 0), back]), (len(a), len(a) + gap_frames)
    elif kind == "jump_back":
        a2 = a[::-1][:12]
        g = np.repeat(a[-1:], gap_frames, 0)
        pos = np.vstack([a, g, b, np.repeat(b[-1:], gap_frames, 0), a2])
        keep_gap = (len(a), len(a) + gap_frames, len(a) + gap_frames + len(b), len(a) + 2 * gap_frames + len(b))
    elif kind in ("clean", "blackout"):
        pos = _path([(-0.040, 0.000, z), (-0.028, 0.004, z), (0.030, 0.002, z)], 0.0008)
        mid = len(a) // 2
        keep_gap = (mid, mid + gap_frames) if kind == "blackout" else (0, 0)
    else:
        raise ValueError(f"kind must be one of {FLIGHTS}")
    pos[:, :2] *= lateral
    poses = _poses(pos, seed)
    cfg = SimConfig(width=width, height=height, frames=len(poses), fps=FPS, seed=seed, scene_from=scene_from)
    camera = make_camera(cfg)
    if scene_from:
        from lapnav.sim.keyframe import make_keyframe_scene

        scene = make_keyframe_scene(cfg)
    else:
        scene = make_scene(seed)
    gaps = list(zip(keep_gap[::2], keep_gap[1::2]))
    idx = [i for i in range(len(poses)) if not any(g0 <= i < g1 for g0, g1 in gaps)]
    frames = list(iter_frames(cfg, scene, camera, poses, indices=idx))
    return frames, camera, scene


def surface_error(scene, p: np.ndarray) -> np.ndarray:
    """(N,) m: distance of world points ``p`` (N,3) from the procedural surface (height difference over the
    local slope's normal; NaN off the grid)."""
    h, hx, hy = scene.sample_height(p[:, 0].astype(np.float64), p[:, 1].astype(np.float64))
    return np.abs(p[:, 2] - h) / np.sqrt(1.0 + hx * hx + hy * hy)


def run(frames, camera, cfg: FusionConfig | None = None):
    f = Fusion(cfg or FusionConfig(), camera)
    res = [f.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp) for fr in frames]
    return f, res


def final_segment(f: Fusion, k: int) -> tuple[int, np.ndarray]:
    """The segment a pose recorded in segment ``k`` is in now, and the transform into it."""
    T = np.eye(4)
    while k in f.segment_links:
        k, T_jk = f.segment_links[k]
        T = T_jk @ T
    return k, T


def per_segment_errors(f: Fusion, frames, res) -> dict[int, np.ndarray]:
    """{final segment: (K, 2) errors (m, rad)} of the tracked poses in verified segments, each segment aligned to
    the ground truth by its own first verified pose (rigid, no fit: the error includes drift)."""
    from lapnav.geometry import rotation_angle

    groups: dict[int, list] = {}
    for fr, r in zip(frames, res):
        if r.verified:
            k, T = final_segment(f, r.segment)
            groups.setdefault(k, []).append((fr.gt_pose, T @ r.T_map_cam))
    out = {}
    for k, pairs in groups.items():
        # align by the SE(3) fit over the segment (the ATE alignment), then per-pose errors
        from lapnav.metrics import trajectory_errors

        est, gt = np.array([p[1] for p in pairs]), np.array([p[0] for p in pairs])
        T_wm = np.asarray(trajectory_errors(est, gt, degenerate_ratio=1.01)["T_world_map"], float)
        errs = []
        for G, E in zip(gt, est):
            D = inv_T(G) @ T_wm @ E
            errs.append((np.linalg.norm(D[:3, 3]), rotation_angle(D[:3, :3])))
        out[k] = np.array(errs)
    return out


@pytest.fixture(scope="module")
def flights():
    return {}


def flight(flights, kind):
    if kind not in flights:
        flights[kind] = segment_flight(kind)
    return flights[kind]


def test_config_range_and_off():
    assert FusionConfig().new_segment_after > 0  # on by default
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="new_segment_after"):
            FusionConfig(new_segment_after=bad)
    with pytest.raises(ValueError, match="segment_reloc_period"):
        FusionConfig(segment_reloc_period=0)


def test_new_tissue_after_a_gap_starts_a_verified_segment(flights):
    frames, camera, _ = flight(flights, "new_tissue")
    t0 = time.perf_counter()
    f, res = run(frames, camera)
    assert time.perf_counter() - t0 < 240
    n_a = sum(fr.gt_pose[0, 3] < 0 for fr in frames)
    assert all(r.tracked and r.segment == 0 for r in res[:n_a])
    starts = [i for i, r in enumerate(res) if r.status is Status.NEW_SEGMENT]
    assert len(starts) == 1 and f.segments_started == 1 and f.segments_merged == 0, [r.message for r in res]
    s = starts[0]
    # lost (relocalization failing) from the gap until the bound, then the new segment, frame map_1
    assert all(r.status is Status.LOST for r in res[n_a:s])
    dt = res[s].stamp - res[n_a].stamp
    assert dt >= f.cfg.new_segment_after - 1e-9 and s - n_a >= f.cfg.new_segment_frames
    assert res[s].segment == 1 and res[s].frame_id == "map_1" and not res[s].segment_verified
    after = res[s + 1 :]
    assert all(r.tracked and r.segment == 1 for r in after)
    k = f.cfg.segment_verify_frames
    assert not any(r.segment_verified for r in after[: k - 1]) and all(r.segment_verified for r in after[k - 1 :])
    assert f.segment_indices() == [0, 1] and f.to_map_data().num_surfels > 0
    assert f.segment_map_data(1).meta["fusion"]["segment"] == 1
    errs = per_segment_errors(f, frames, res)
    assert set(errs) == {0, 1}
    for k, e in errs.items():  # each segment accurate in its own frame
        assert e[:, 0].max() < 5e-4 and e[:, 1].max() < np.radians(0.5), (k, e.max(0))


def test_without_segments_the_camera_stays_lost(flights):
    frames, camera, _ = flight(flights, "new_tissue")
    n_a = sum(fr.gt_pose[0, 3] < 0 for fr in frames)
    f, res = run(frames, camera, FusionConfig(new_segment_after=0.0))
    assert f.segments_started == 0 and all(r.segment == 0 for r in res)
    assert not any(r.tracked for r in res[n_a:])  # the dead end segments remove


@pytest.mark.parametrize("kind", ["clean", "blackout"])
def test_no_segment_without_a_lasting_loss(flights, kind):
    frames, camera, _ = flight(flights, kind)
    f, res = run(frames, camera)
    assert f.segments_started == 0 and all(r.segment == 0 and r.segment_verified for r in res)
    assert all(r.tracked for r in res), [r.message for r in res if not r.tracked]
    f0, res0 = run(frames, camera, FusionConfig(new_segment_after=0.0))
    for a, b in zip(res, res0):  # the same run as without segments
        assert a.status == b.status and np.allclose(a.T_map_cam, b.T_map_cam, atol=1e-9)


def test_jump_back_relocalizes_in_the_older_segment(flights):
    frames, camera, _ = flight(flights, "jump_back")
    f, res = run(frames, camera)
    assert f.segments_started == 1 and f.segments_merged == 0, [r.message for r in res]
    back = next(i for i, r in enumerate(res) if r.status is Status.RELOCALIZED and r.segment == 0)
    assert frames[back].index > frames[back - 1].index + 1  # right after the second gap (or a few frames on)
    assert res[back - 1].segment == 1 and "in segment 0" in res[back].reason
    assert all(r.tracked and r.segment == 0 and r.frame_id == "map" for r in res[back:])
    assert f.segment_indices() == [0, 1]
    errs = per_segment_errors(f, frames, res)
    for k, e in errs.items():
        assert e[:, 0].max() < 5e-4 and e[:, 1].max() < np.radians(0.5), (k, e.max(0))


def test_return_over_the_first_tissue_merges(flights):
    frames, camera, scene = flight(flights, "return")
    t0 = time.perf_counter()
    f, res = run(frames, camera)
    assert time.perf_counter() - t0 < 300
    assert f.segments_started == 1 and f.segments_merged == 1, [r.message for r in res]
    m = [i for i, r in enumerate(res) if r.merged is not None]
    assert len(m) == 1 and res[m[0]].merged == 1 and res[m[0]].segment == 0
    assert all(r.segment == 0 and r.frame_id == "map" for r in res[m[0] :])
    assert f.segment_indices() == [0] and 1 in f.segment_links
    # every verified pose, mapped through the merge, in one frame with segment 0's: one alignment fits them all
    errs = per_segment_errors(f, frames, res)
    assert set(errs) == {0}
    e = errs[0]
    assert e[:, 0].max() < 1e-3 and e[:, 1].max() < np.radians(1.0), e.max(0)
    # the merged map against the ground-truth surface, in the frame of segment 0's first pose
    T_wm = frames[0].gt_pose
    a = f.surfel_arrays(f.cfg.association.confidence_stable)
    p = a["positions"].astype(np.float64) @ T_wm[:3, :3].T + T_wm[:3, 3]
    d = surface_error(scene, p)
    assert len(p) > 1000 and np.median(d) < 5e-4 and np.mean(d > 2e-3) < 0.02, (np.median(d), np.mean(d > 2e-3))


def test_a_continued_map_keeps_its_segments(flights, tmp_path):
    """A restarted fusion_node continues MAP_DIR with its segments (MAP_DIR/segments/<k>/): a camera over segment
    1's tissue is found there (not lost for good, not in a new segment), posed as the first run posed it, and
    the next save writes both segments again (none is lost)."""
    from lapnav.localization.database import map_finalizer
    from lapnav.mapdir import read_map, write_map
    from lapnav.pipeline import read_segments, segment_maps, write_segments

    frames, camera, _ = flight(flights, "new_tissue")
    f, res = run(frames, camera)
    assert f.segment == 1 and f.segment_indices() == [0, 1]
    d = tmp_path / "map"
    write_map(d, f.to_map_data(), finalize=map_finalizer())
    assert write_segments(d, segment_maps(f)) == [1]

    g = Fusion(FusionConfig(), camera)
    g.load_map(read_map(d))
    maps, problems = read_segments(d)
    assert problems == {} and g.load_segments(maps) == [1]
    assert maps[1].meta["fusion"]["segment_verified"] is True and g.segments[1].verified  # verified when saved
    tail = [(fr, r) for fr, r in zip(frames, res) if r.verified and r.segment == 1][-8:]
    out = [g.process(fr.gt_depth.astype(np.float32), fr.left, fr.stamp) for fr, _ in tail]
    found = next(i for i, r in enumerate(out) if r.tracked)
    assert found <= 2 and out[found].status is Status.RELOCALIZED and "in segment 1" in out[found].reason
    assert all(r.tracked and r.segment == 1 and r.frame_id == "map_1" for r in out[found:])
    for (_, first), again in zip(tail[found:], out[found:]):
        D = inv_T(first.T_map_cam) @ again.T_map_cam
        assert np.linalg.norm(D[:3, 3]) < 1e-3, D  # where the first run posed it, in map_1
    assert g.segment_indices() == [0, 1] and g.segments_started == 0
    assert set(segment_maps(g)) == {1} and g.to_map_data().num_surfels == read_map(d).num_surfels


def test_load_segments_refuses_what_it_cannot_continue(flights):
    import dataclasses

    frames, camera, _ = flight(flights, "new_tissue")
    f, _ = run(frames[:20], camera)
    m = f.to_map_data()
    g = Fusion(FusionConfig(), camera)
    with pytest.raises(ValueError, match="load_map"):
        g.load_segments({1: m})  # not a continued map
    g.load_map(m)
    with pytest.raises(ValueError, match="keyframes"):
        g.load_segments({1: dataclasses.replace(m, keyframes=[])})
    with pytest.raises(ValueError, match=">= 1"):
        g.load_segments({0: m})
    assert g.segment_indices() == [0]  # nothing loaded
    assert g.load_segments({1: m}) == [1] and not g.segments[1].verified  # saved without its verdict: not verified
