"""The live viewer's ROS-free core (lapnav.viewer): throttling, the entity layout of what it logs, read back from
a saved .rrd; the namespace filter of /diagnostics; 'no data' when the graph stops."""

from __future__ import annotations

import numpy as np
import pytest

from lapnav.geometry import make_T

K = np.array([[267.5, 0, 159.5], [0, 267.5, 127.5], [0, 0, 1.0]])


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def _t(row):
    return row["time"]  # rows come chunk by chunk (one chunk per set of timelines): order them by time


def _stream(tmp_path, **kw):
    from lapnav.viewer import LiveStream, ViewerConfig

    clock = Clock()
    s = LiveStream(ViewerConfig(save=str(tmp_path / "v.rrd"), **kw), clock=clock)
    s.open()
    return s, clock


def test_rate_gate_and_decimation():
    from lapnav.viewer import RateGate, decimation

    g = RateGate(0.5)
    assert [g(t) for t in (0.0, 0.2, 0.49, 0.5, 0.6, 1.2)] == [True, False, False, True, False, True]
    assert all(RateGate(0.0)(t) for t in (0.0, 0.0))
    assert decimation(640, 320) == 2 and decimation(320, 320) == 1 and decimation(1280, 500) == 3
    assert decimation(640, 0) == 1


def test_stamp_gate_thins_poses_by_the_camera_clock():
    from lapnav.viewer import StampGate

    g = StampGate(10.0)  # 20 and 30 frames/s in: every 2nd and every 3rd pose
    assert [g(1.0 + 0.05 * i) for i in range(6)] == [True, False, True, False, True, False]
    g = StampGate(10.0)
    assert sum(g(1.0 + i / 30) for i in range(30)) == 10
    assert g(0.5) and not g(0.52)  # the stamps went back (another run): at once, then thinned again


def test_poses_are_thinned_but_the_path_has_every_one(tmp_path):
    from lapnav.geometry import make_T
    from lapnav.viewer.readback import read_rrd

    s, _ = _stream(tmp_path, pose_rate=10.0, path_period=0.0)
    for i in range(20):  # 1 s of a 20 frames/s camera
        assert s.pose(1.0 + 0.05 * i, make_T(t=[0.001 * i, 0, 0]))
        s.tracking(1.0 + 0.05 * i, 0, "ok", "tracking", 100 + i)
    s.close()
    rows = read_rrd(tmp_path / "v.rrd")
    frusta = [r["Transform3D:translation"][0][0] for r in rows["/map/camera"] if r.get("Transform3D:translation")]
    assert frusta == pytest.approx([0.002 * i for i in range(10)])
    last = max((r["LineStrips3D:strips"][0] for r in rows["/map/trajectory"]), key=len)
    assert np.array(last)[:, 0] == pytest.approx([0.001 * i for i in range(20)])
    assert len(rows["/tracking/surfels"]) == 10
    assert s.counts["tracking"] == 20


def test_one_gate_per_stamp_keeps_layers_together(tmp_path):
    s, _ = _stream(tmp_path, image_rate=2.0)
    # image of stamp 1 at t=0 chosen, its depth (later) too; stamp 2 at t=0.1 not, nor its depth
    assert s.choose(1, now=0.0) and not s.choose(2, now=0.1) and s.choose(1, now=0.3) and not s.choose(2, now=0.4)
    assert s.choose(3, now=0.6)  # 0.5 s later: the next one
    s.close()


def test_saved_recording_has_the_entity_tree_and_values(tmp_path):
    from lapnav.viewer.readback import read_rrd

    s, clock = _stream(tmp_path, image_width=160)
    s.camera(K, 320, 256)
    rng = np.random.default_rng(1)
    for i in range(3):
        t = 1.0 + 0.1 * i
        clock.t += 0.1
        s.image(t, rng.integers(0, 255, (256, 320, 3), dtype=np.uint8))
        d = np.full((256, 320), 0.05, np.float32)
        d[:10] = np.nan
        s.depth(t, d)
        s.confidence(t, np.full((256, 320), 0.5, np.float32))
        s.instrument_mask(t, np.where(np.arange(320)[None, :] > 300, 255, 0).repeat(256, 0).astype(np.uint8))
        assert s.pose(t, make_T(t=[0.001 * i, 0, 0]))
        s.tracking(t, 0 if i else 1, "ok" if i else "initialised: first frame", "tracking" if i else "initialising", 50)
    pts = rng.normal(size=(400, 3)) * 0.01 + [0, 0, 0.06]
    s.surfels(1.2, pts, rng.integers(0, 255, (400, 3)), np.full(400, 0.0004))
    s.surfels(1.2, pts, None, None)  # the same map again (fusion republishes it): not logged twice
    s.static_transform("left_camera_optical_frame", "right_camera_optical_frame", make_T(t=[0.0043, 0, 0]))
    s.static_transform("map", "map_1", make_T(t=[0.01, 0, 0]))
    assert s.pose(1.3, make_T(t=[0.001, 0, 0]), "map_1")  # a segment's pose, placed in map
    assert not s.pose(1.4, np.eye(4), "map_7")  # a frame nobody placed: refused
    s.diagnostics(
        {
            "lapnav/fusion_node": {
                "level": 0,
                "message": "tracking",
                "values": {
                    "processed_hz": "9.5",
                    "input_hz /stereo/depth": "10",
                    "drops_stale": "3",
                    "drops_invalid": "0",
                },
            }
        }
    )
    s.close()
    rows = read_rrd(tmp_path / "v.rrd")
    for e in (
        "/map",
        "/map/camera",
        "/map/camera/left",
        "/map/camera/left/image",
        "/map/camera/left/depth",
        "/map/camera/left/confidence",
        "/map/camera/left/instrument_mask",
        "/map/camera/right",
        "/map/surfels",
        "/map/trajectory",
        "/tracking",
        "/tracking/log",
        "/tracking/surfels",
        "/diagnostics/processed_hz/fusion_node",
        "/diagnostics/input_hz/fusion_node/stereo_depth",
        "/diagnostics/drops/fusion_node/stale",
        "/diagnostics/state/fusion_node",
    ):
        assert e in rows, e
    pin = rows["/map/camera/left"][0]
    assert pin["Pinhole:resolution"][0] == pytest.approx([160, 128])
    assert np.asarray(pin["Pinhole:image_from_camera"][0]).reshape(3, 3).T[0, 0] == pytest.approx(133.75)
    depth = [r for r in rows["/map/camera/left/depth"] if r.get("DepthImage:buffer")]
    assert len(depth) == 3
    buf = np.frombuffer(bytes(depth[0]["DepthImage:buffer"][0]), np.uint16).reshape(128, 160)
    assert buf[0, 0] == 0 and buf[-1, -1] == 50  # NaN -> 0, 0.05 m -> 50 mm, decimated to 160 px
    poses = [r for r in rows["/map/camera"] if r.get("Transform3D:translation")]
    assert [p["Transform3D:translation"][0][0] for p in poses] == pytest.approx([0, 0.001, 0.002, 0.011])
    strips = [r["LineStrips3D:strips"][0] for r in sorted(rows["/map/trajectory"], key=_t)]
    assert np.array(strips[0])[:, 0] == pytest.approx([0, 0.001])  # drawn from the poses, from the second on
    assert len([r for r in rows["/map/surfels"] if r.get("Points3D:positions")]) == 1
    states = [r["StateChange:state"][0] for r in rows["/tracking"] if r.get("StateChange:state")]
    assert states == ["initialising", "tracking"]
    assert [r["Scalars:scalars"][0] for r in rows["/diagnostics/processed_hz/fusion_node"]] == [9.5]
    assert "/diagnostics/drops/fusion_node/invalid" not in rows  # no plot of zeros


def test_no_data_after_the_graph_stops(tmp_path):
    from lapnav.viewer.readback import read_rrd

    s, clock = _stream(tmp_path, stale_after=2.0)
    s.tracking(1.0, 0, "ok", "tracking")
    clock.t += 1.0
    s.heartbeat()
    clock.t += 1.5
    s.heartbeat()
    s.heartbeat()  # once
    clock.t += 0.5
    s.tracking(5.0, 0, "ok", "tracking")  # the graph is back
    s.close()
    rows = sorted((r for r in read_rrd(tmp_path / "v.rrd")["/tracking"] if r.get("StateChange:state")), key=_t)
    assert [r["StateChange:state"][0] for r in rows] == ["tracking", "no data", "tracking"]


def test_diagnostics_of_another_namespace_are_left_out():
    from lapnav.viewer import status_in_namespace

    cam1 = {"received /cam1/stereo/depth": "3", "input_hz /cam1/stereo/left/image_rect": "10"}
    root = {"received /stereo/depth": "3"}
    assert status_in_namespace(cam1, "/cam1") and status_in_namespace(cam1, "cam1/")
    assert not status_in_namespace(root, "/cam1") and not status_in_namespace(cam1, "/cam2")
    assert status_in_namespace(root, "") and status_in_namespace(cam1, "/")
    assert not status_in_namespace({"received /cam10/stereo/depth": "1"}, "/cam1")


def test_config_refuses_nonsense():
    from lapnav.viewer import LiveStream, ViewerConfig

    with pytest.raises(ValueError):
        ViewerConfig(image_rate=0.0)
    with pytest.raises(ValueError):
        ViewerConfig(grpc_port=0)
    with pytest.raises(ValueError, match="nowhere to stream"):
        LiveStream(ViewerConfig()).open()


def test_web_url_points_the_page_at_the_stream():
    from lapnav.viewer import web_url

    u = web_url(9090, "rerun+http://0.0.0.0:9876/proxy", host="10.0.0.5")
    assert u == "http://10.0.0.5:9090/?url=rerun%2Bhttp%3A%2F%2F10.0.0.5%3A9876%2Fproxy"


def test_lapnav_view_options_become_viewer_node_parameters(capsys):
    import argparse

    from lapnav_ros.cli import view
    from lapnav_ros.cli.main import main

    p = argparse.ArgumentParser()
    view.add_arguments(p)
    argv = view.ros_args(p.parse_args(["--web", "--port", "8080", "--ns", "cam1/", "--save", "x.rrd"]))
    assert argv[:3] == ["--ros-args", "-r", "__ns:=/cam1"]
    pairs = {argv[i + 1] for i in range(len(argv) - 1) if argv[i] == "-p"}
    assert {"web:=true", "web_port:=8080", "save:=x.rrd", "spawn:=false", "connect:=''"} <= pairs
    assert main(["view"]) == 2 and "nowhere to show" in capsys.readouterr().err  # before any ROS import
    assert main(["view", "--save", "x.rrd", "--image-rate", "0"]) == 2
