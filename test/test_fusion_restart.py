"""A young map that loses the camera restarts on the frame (FusionConfig.restart_within) instead of relocalizing
forever against one frame (the live graph's start: the first frames follow its longest pauses), unless
relocalization against its first keyframes finds the frame; the new map tracks the frames after it, with poses
right relative to its origin; an older map is not restarted. A young map's frame tracked far without a velocity
takes its verified relocalized pose (FusionConfig.young_confirm_motion)."""

import dataclasses

import numpy as np
import pytest

from lapnav.fusion import Fusion, FusionConfig, Status
from lapnav.geometry import inv_T
from lapnav.sim import SimConfig
from lapnav.sim.sequence import iter_frames, prepare

SIM = SimConfig(width=320, height=256, frames=40, motion="follow", seed=5)


@pytest.fixture(scope="module")
def flight():
    scene, cam, poses, _ = prepare(SIM)
    return cam, list(iter_frames(SIM, scene, cam, poses))


@pytest.fixture(scope="module")
def jump(flight):
    """Frame 0 of the flight, then frames 25-29 of another tissue's flight (seed 6): a jump to tissue the map has
    never seen (the same flight's frame 25 still shares tissue with frame 0: relocalization finds it)."""
    cam, frames = flight
    other = dataclasses.replace(SIM, seed=6)
    scene, cam6, poses, _ = prepare(other)
    assert np.allclose(cam6.K, cam.K)
    return cam, [frames[0]] + list(iter_frames(other, scene, cam6, poses))[25:30]


def _run(cam, frames, order, **cfg):
    fusion = Fusion(dataclasses.replace(FusionConfig(), **cfg), cam)
    return fusion, [fusion.process(frames[i].gt_depth, frames[i].left, frames[i].stamp) for i in order]


def test_young_map_restarts_on_the_frame_it_lost(jump):
    cam, frames = jump
    order = [0, 1, 2, 3, 4, 5]
    fusion, res = _run(cam, frames, order)
    assert res[0].status == "initialised"
    assert res[1].status is Status.RESTARTED and res[1].reason and res[1].tracked and res[1].fused
    assert res[1].message == f"initialised: map restarted ({res[1].reason})"  # the line logs and reports show
    assert fusion.restarts == 1
    assert np.allclose(res[1].T_map_cam, np.eye(4))  # the new map's origin
    assert all(r.status == "ok" for r in res[2:]), [r.status for r in res]
    # the poses are right relative to the new origin (the other flight's frame 25)
    T0 = frames[1].gt_pose
    for i, r in zip(order[2:], res[2:]):
        gt = inv_T(T0) @ frames[i].gt_pose
        assert np.linalg.norm(r.T_map_cam[:3, 3] - gt[:3, 3]) < 5e-4
    assert [s for s, _ in fusion.trajectory] == [frames[i].stamp for i in order[1:]]


def test_without_restart_the_same_jump_is_lost(jump):
    cam, frames = jump
    fusion, res = _run(cam, frames, [0, 1], restart_within=0)
    assert not res[1].tracked and res[1].state == "lost" and fusion.restarts == 0


def test_an_established_map_is_not_restarted(flight):
    cam, frames = flight
    order = list(range(8)) + [30]
    fusion, res = _run(cam, frames, order, restart_within=5)
    assert all(r.tracked for r in res[:-1])
    assert res[-1].status not in (Status.INITIALISED, Status.RESTARTED) and fusion.restarts == 0


def test_a_misfit_in_a_steady_young_stream_is_lost_not_restarted(flight):
    """Three frames at the stream's rate, then one from 27 frames away at the next frame's stamp (a glitch, not
    a pause): lost and not fused, although the map is young."""
    cam, frames = flight
    fusion = Fusion(FusionConfig(), cam)
    for fr in frames[:3]:
        assert fusion.process(fr.gt_depth, fr.left, fr.stamp).tracked
    n = fusion.num_surfels
    r = fusion.process(frames[30].gt_depth, frames[30].left, frames[3].stamp)
    assert r.state == "lost" and not r.fused and fusion.restarts == 0 and fusion.num_surfels == n


def _error_mm(frames, i, T_map_cam, origin=0) -> float:
    gt = inv_T(frames[origin].gt_pose) @ frames[i].gt_pose
    return float(np.linalg.norm(T_map_cam[:3, 3] - gt[:3, 3]) * 1e3)


def test_a_young_map_relocalizes_a_jump_its_odometry_cannot_follow(flight):
    """The map's second frame 12 frames on (0.16 of the depth: beyond the odometry's reach from a pose without
    velocity; the map restarted there before) is found by relocalization against the first frame's keyframe
    and verified: the map keeps its origin and goes on, every pose right."""
    cam, frames = flight
    order = [0, 12, 13, 14]
    fusion, res = _run(cam, frames, order)
    assert res[1].status is Status.RELOCALIZED and res[1].reason.startswith("young map: relocalized")
    assert fusion.restarts == 0 and all(r.status == "ok" for r in res[2:]), [r.status for r in res]
    for i, r in zip(order, res):
        assert _error_mm(frames, i, r.T_map_cam) < 0.05, (i, r.status)
    assert [s for s, _ in fusion.trajectory] == [frames[i].stamp for i in order]


def test_a_young_map_frame_tracked_far_without_velocity_takes_its_relocalized_pose(flight):
    """Frame 10 as the map's second frame (0.13 of the depth from the first): the odometry from the first pose
    settles in a wrong minimum ~0.5 mm off that passes every other check (young_confirm_motion 0 and
    check_peak_reject 0: the pose reported as tracked); the texture's peak test alone refuses it, and so does
    young_confirm_motion alone: relocalization's verified pose is taken, right to 0.05 mm. A small step (frame
    4) keeps the odometry's answer, at no relocalization cost."""
    cam, frames = flight
    _, res = _run(cam, frames, [0, 10], young_confirm_motion=0.0, check_peak_reject=0.0)
    assert res[1].status == "ok" and _error_mm(frames, 10, res[1].T_map_cam) > 0.2
    _, res = _run(cam, frames, [0, 10], young_confirm_motion=0.0)
    assert res[1].status is Status.RELOCALIZED and _error_mm(frames, 10, res[1].T_map_cam) < 0.05
    _, res = _run(cam, frames, [0, 10], check_peak_reject=0.0)
    assert res[1].status is Status.RELOCALIZED and _error_mm(frames, 10, res[1].T_map_cam) < 0.05
    _, res = _run(cam, frames, [0, 10])
    assert res[1].status is Status.RELOCALIZED and _error_mm(frames, 10, res[1].T_map_cam) < 0.05
    _, res = _run(cam, frames, [0, 4])
    assert res[1].status == "ok" and _error_mm(frames, 4, res[1].T_map_cam) < 0.05


def test_a_jump_found_by_relocalization_is_not_taken_as_a_velocity(flight):
    """The camera jumps back to the flight's start (a recording looped, the scope moved while unseen): lost, then
    relocalized on the next frame. The motion from the last tracked frame to that pose is the jump, not the
    camera's velocity; extrapolated, it put the frame after two dropped ones (a live graph's gap) as far again
    and lost it. It starts from the relocalized pose at rest: tracked, right."""
    cam, frames = flight
    fusion = Fusion(FusionConfig(), cam)
    dt = frames[1].stamp - frames[0].stamp
    order = list(range(16)) + [0, 1, None, None, 4, 5]  # None: a frame the graph dropped (its stamp passes)
    res = {}
    for k, i in enumerate(order):
        if i is not None:
            res[k] = (i, fusion.process(frames[i].gt_depth, frames[i].left, frames[0].stamp + k * dt))
    (_, jump), (_, found), (_, after), (_, next_) = (res[k] for k in (16, 17, 20, 21))
    assert jump.state == "lost" and found.status is Status.RELOCALIZED
    assert after.status == "ok" and next_.status == "ok", (after.reason, next_.reason)
    for k in (17, 20, 21):
        i, r = res[k]
        assert _error_mm(frames, i, r.T_map_cam) < 0.05
