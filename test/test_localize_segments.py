"""/localize over map segments (issue 30): a map directory whose segment 0 shows one tissue and whose
MAP_DIR/segments/1/ another (as fusion writes them after a lasting loss over new tissue). Queries of either
tissue, from another motion than the maps', get their pose in their own segment's frame (map, map_1), accurate
against the simulator's exact ground truth; a query of a third tissue gets none; a damaged segment is left out
and the map still serves. Ends with localization_node answering in map_1 over ROS."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from lapnav.localization.database import map_finalizer
from lapnav.localization.reference_map import map_from_ground_truth
from lapnav.localization.segments import SegmentedLocalizer, segment_dirs
from lapnav.mapdir import write_map
from lapnav.metrics.localization import localization_errors

pytest.importorskip("lapnav.sim")
from helpers.sim_frames import sample_frames  # noqa: E402  (after the skip: it needs lapnav.sim)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # fixture in conftest.py

W, H = 320, 256


def frames_of(seed, motion, count, frames):
    return sample_frames(seed, motion, count, frames, W, H)


@pytest.fixture(scope="module")
def segmented_map(tmp_path_factory):
    root = tmp_path_factory.mktemp("segments")
    maps = {}
    for k, seed in ((0, 1), (1, 2)):
        cam, frames = frames_of(seed, "loop", 24, 100)
        m = map_from_ground_truth(cam, frames)
        dest = root / "map" if k == 0 else root / "map" / "segments" / str(k)
        if k:
            dest.parent.mkdir(parents=True, exist_ok=True)
        write_map(dest, m, finalize=map_finalizer())
        maps[k] = m
    return root / "map", maps


def test_each_tissue_is_localized_in_its_own_segment(segmented_map):
    path, maps = segmented_map
    assert list(segment_dirs(path)) == [1]
    loc = SegmentedLocalizer.load(path)
    assert sorted(loc.localizers) == [0, 1]
    for k, seed in ((0, 1), (1, 2)):
        _, queries = frames_of(seed, "follow", 6, 60)
        est, frames = [], []
        for q in queries:
            res, frame = loc.localize(q.left)
            est.append(res.T_map_cam if res.success else None)
            frames.append(frame if res.success else None)
        err = localization_errors(est, np.stack([q.gt_pose for q in queries]), maps[k].T_world_map)
        assert err["recall_2mm_1.5deg"] >= 5 / 6, (k, err)
        assert {f for f in frames if f is not None} == {"map" if k == 0 else "map_1"}, frames
    # a third tissue: no pose in any segment, and the answer says every segment was searched
    _, other = frames_of(5, "follow", 3, 60)
    for q in other:
        res, frame = loc.localize(q.left)
        assert not res.success and "searched 2 map segments" in res.message and frame == "map"


def test_a_damaged_segment_is_left_out(segmented_map, tmp_path):
    src, _ = segmented_map
    path = tmp_path / "map"
    shutil.copytree(src, path)
    (path / "segments" / "1" / "manifest.json").write_text("{not json")
    said = []
    loc = SegmentedLocalizer.load(path, log=said.append)
    assert sorted(loc.localizers) == [0] and any("map segment 1 not loaded" in s for s in said)
    _, queries = frames_of(1, "follow", 2, 60)
    assert all(loc.localize(q.left)[0].success for q in queries)  # segment 0 still serves


@pytest.mark.ros
@pytest.mark.timeout(240)
def test_localization_node_answers_in_the_segment_frame(segmented_map, tmp_path):
    """localization_node on the segmented map: a query of segment 1's tissue gets success in frame map_1."""
    import subprocess
    import sys

    import msg_adapters as ma
    from helpers.ros import RosTestNode, ros_env, stop_group
    from lapnav_interfaces.srv import Localize

    path, _ = segmented_map
    env = ros_env(tmp_path)
    node = subprocess.Popen(
        [sys.executable, "-m", "lapnav_ros.nodes.localization_node", "--ros-args", "-p", f"map_dir:={path}"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    ros = RosTestNode()
    try:
        cli = ros.node.create_client(Localize, "/localize")
        assert ros.spin_until(cli.service_is_ready, 120, node), "localization_node not up"
        _, queries = frames_of(2, "follow", 1, 60)
        req = Localize.Request()
        req.image = ma.array_to_image(queries[0].left, "rgb8", None, "left")
        fut = cli.call_async(req)
        assert ros.spin_until(fut.done, 60, node), "no answer"
        resp = fut.result()
        assert resp.success, resp.message
        assert resp.pose.header.frame_id == "map_1" and "map segment 1" in resp.message
    finally:
        ros.close()
        stop_group(node, 20)
