"""Map segments in fusion_node (issue 30 item 4): fed a flight whose camera goes on to new tissue after a gap, lock
step (each depth frame's /lapnav/tracking verdict awaited), the node publishes the poses of the new segment in
frame ``map_1`` (/lapnav/pose, /lapnav/tracking's segment), those before in ``map``, and /lapnav/save_map writes
segment 0 to map_dir and the unmerged segment 1 to ``map_dir/segments/1/`` (a full map directory). Restarted on that
map_dir, the node continues both: the camera over segment 1's tissue is found in map_1, and the next save writes
segment 1 again (a restart never drops a segment from disk)."""

from __future__ import annotations

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.timeout(300)]


def test_fusion_node_publishes_and_saves_segments(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from std_srvs.srv import Trigger
    from test_segments import segment_flight

    import msg_adapters as ma
    from helpers.ros import fed_fusion_node
    from lapnav.mapdir import read_map
    from lapnav_ros.qos import RELIABLE_QOS
    from lapnav_ros.sequence import write_sequence_bag

    frames, camera, _ = segment_flight("new_tissue")
    write_sequence_bag(tmp_path / "bag", camera, frames, None)
    map_dir = tmp_path / "map"
    params = ("autosave_period:=0.0", "track_images:=false")
    with fed_fusion_node(tmp_path / "bag", tmp_path, map_dir, *params) as (io, p, bag_frames):
        verdicts: dict[float, dict] = {}

        def on_tracking(msg):
            for st in msg.status:
                verdicts[round(ma.stamp_to_sec(msg.header.stamp), 6)] = {
                    "message": st.message,
                    **{kv.key: kv.value for kv in st.values},
                }

        io.ros.node.create_subscription(DiagnosticArray, "/lapnav/tracking", on_tracking, RELIABLE_QOS)
        for fr in bag_frames:
            key = round(fr.stamp, 6)
            for _ in range(3):  # best-effort transport on a busy host: again until its verdict comes
                io.frame(fr, fr.stamp, wait=0.0)
                if io.ros.spin_until(lambda k=key: k in verdicts, 15, p):
                    break
            assert key in verdicts, (tmp_path / "fusion.log").read_text()[-3000:]
        seg = [verdicts[round(fr.stamp, 6)]["segment"] for fr in bag_frames]
        start = next(i for i, v in enumerate(bag_frames) if verdicts[round(v.stamp, 6)]["segment"] == "map_1")
        assert "new segment 1" in verdicts[round(bag_frames[start].stamp, 6)]["message"]
        assert set(seg[:start]) == {"map"} and set(seg[start:]) == {"map_1"}, seg
        assert io.ros.spin_until(lambda: len(io.poses) >= len(bag_frames) - 20, 10, p)
        frame_of = {round(ma.stamp_to_sec(m.header.stamp), 6): m.header.frame_id for m in io.poses}
        for i, fr in enumerate(bag_frames):
            k = round(fr.stamp, 6)
            if k in frame_of:
                assert frame_of[k] == ("map" if i < start else "map_1"), (i, frame_of[k])
        assert sum(v == "map_1" for v in frame_of.values()) >= len(bag_frames) - start - 2
        client = io.ros.node.create_client(Trigger, "/lapnav/save_map")
        assert client.wait_for_service(timeout_sec=20)
        fut = client.call_async(Trigger.Request())
        assert io.ros.spin_until(lambda: fut.done(), 120, p) and fut.result().success, fut.result()
    m0 = read_map(map_dir)
    m1 = read_map(map_dir / "segments" / "1")
    assert m0.num_surfels > 1000 and m1.num_surfels > 1000
    assert "segment" not in m0.meta.get("fusion", {}) and m1.meta["fusion"]["segment"] == 1

    # the node restarted on its map_dir: the last frames (over segment 1's tissue) are found in map_1
    (tmp_path / "fusion.log").rename(tmp_path / "fusion_first.log")
    with fed_fusion_node(tmp_path / "bag", tmp_path, map_dir, *params) as (io, p, bag_frames):
        verdicts.clear()
        io.ros.node.create_subscription(DiagnosticArray, "/lapnav/tracking", on_tracking, RELIABLE_QOS)
        tail = bag_frames[-8:]
        for fr in tail:
            key = round(fr.stamp, 6)
            for _ in range(3):
                io.frame(fr, fr.stamp, wait=0.0)
                if io.ros.spin_until(lambda k=key: k in verdicts, 30, p):
                    break
        got = [verdicts.get(round(fr.stamp, 6), {}) for fr in tail]
        log = (tmp_path / "fusion.log").read_text()
        assert "segments 1" in log, log[-3000:]
        tracked = [v for v in got if v.get("tracked") == "true"]
        assert len(tracked) >= 5 and all(v["segment"] == "map_1" for v in tracked), (got, log[-3000:])
        assert any("in segment 1" in v["message"] for v in tracked), got
        client = io.ros.node.create_client(Trigger, "/lapnav/save_map")
        assert client.wait_for_service(timeout_sec=20)
        fut = client.call_async(Trigger.Request())
        assert io.ros.spin_until(lambda: fut.done(), 120, p) and fut.result().success, fut.result()
    assert read_map(map_dir / "segments" / "1").num_surfels >= m1.num_surfels
    assert read_map(map_dir).num_surfels >= 0.98 * m0.num_surfels
