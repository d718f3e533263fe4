"""Instrument masks in the live graph (CONTRACT 5): depth_node pairs each stereo pair with the mask of its stamp
(``instrument_mask_topic``), publishes NaN depth there and /stereo/instrument_mask with the depth's header;
fusion_node passes the mask of a frame's stamp to fusion, which then fuses nothing from the masked pixels, and
once it has seen a mask stream drops a frame whose mask does not come (or is malformed) instead of fusing it
unmasked; run-bag --live --instrument-mask ground_truth replays the bag's exact masks into the graph and
reconstructs the tissue as the in-process run with the same option does."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from helpers.ros import RosTestNode, lapnav, log_text, node_process
from helpers.stereo import node_camera, textured_pair

pytestmark = [pytest.mark.ros]


@pytest.fixture(scope="module")
def instruments_bag(tmp_path_factory):
    """20 frames, 320 x 256, two instruments (~13 % of the view), /ground_truth/instrument_mask."""
    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    out = tmp_path_factory.mktemp("instruments") / "bag"
    seq = simulate(SimConfig(width=320, height=256, frames=20, motion="follow", seed=0, instruments=2))
    write_sequence_bag(out, seq.camera, seq.frames, seq.gt_points)
    return out


def _drops(diags, node: str) -> dict[str, int]:
    """The drop counts in ``node``'s newest /diagnostics message."""
    for msg in reversed(diags):
        for st in msg.status:
            if node in st.name:
                return {kv.key: int(float(kv.value)) for kv in st.values if kv.key.startswith("drops_")}
    return {}


@pytest.mark.timeout(90)
def test_depth_node_masks_depth_and_publishes_the_mask(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image

    import msg_adapters as ma
    from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS

    ros = RosTestNode()
    try:
        depth, masks, diags = {}, {}, []
        n = ros.node
        n.create_subscription(
            Image, "/stereo/depth", lambda m: depth.setdefault(ma.stamp_to_sec(m.header.stamp), m), SENSOR_QOS
        )
        n.create_subscription(
            Image, "/stereo/instrument_mask", lambda m: masks.setdefault(ma.stamp_to_sec(m.header.stamp), m), SENSOR_QOS
        )
        n.create_subscription(DiagnosticArray, "/diagnostics", diags.append, RELIABLE_QOS)
        pm = n.create_publisher(Image, "/test/instrument_mask", SENSOR_QOS)
        pl, pr, il, ir = ros.stereo_publishers("image_rect")
        cam = node_camera()
        left, right = textured_pair()
        h, w = left.shape[:2]
        mask = np.zeros((h, w), bool)
        mask[40:90, 60:100] = True  # an instrument
        mask[5, 150] = True  # and a single pixel
        big = np.zeros((2 * h, 2 * w), np.uint8)  # at twice the size: a pixel masked when any of its block is
        big[2 * 70 + 1, 2 * 20] = 255
        big[80:82, 200:204] = 255
        expect_big = np.zeros((h, w), bool)
        expect_big[70, 20] = True
        expect_big[40, 100:102] = True
        # search_track off: every frame searches the same range, so that the unmasked frame is comparable
        cmd = ["depth_node", "--ros-args", "-p", "instrument_mask_topic:=/test/instrument_mask"]
        cmd += ["-p", "search_track:=false", "-p", "diagnostics_period:=0.5"]
        with node_process(cmd, tmp_path, "depth") as proc:
            assert ros.spin_until(
                lambda: (
                    pl.get_subscription_count() > 0
                    and pm.get_subscription_count() > 0
                    and n.count_publishers("/stereo/instrument_mask") > 0
                ),
                60,
                proc,
            ), log_text(tmp_path, "depth")
            ros.spin_until(lambda: False, 0.5)
            for _ in range(3):
                il.publish(ma.model_to_camera_info(cam.left, 1.0))
                ir.publish(ma.model_to_camera_info(cam.right, 1.0))
                ros.spin_until(lambda: False, 0.2)

            def pair(stamp, m=None):  # best-effort transport: again (new stamps are not needed) until its depth
                for _ in range(3):
                    if m is not None:
                        pm.publish(m)
                    pl.publish(ma.array_to_image(left, "rgb8", stamp, "l"))
                    pr.publish(ma.array_to_image(right, "rgb8", stamp, "r"))
                    if ros.spin_until(lambda: stamp in depth, 10, proc):
                        return ma.image_to_array(depth[stamp])
                raise AssertionError(f"no depth for {stamp}\n" + log_text(tmp_path, "depth")[-3000:])

            d_mask = pair(2.0, ma.array_to_image(np.where(mask, 255, 0).astype(np.uint8), "mono8", 2.0, "l"))
            d_big = pair(3.0, ma.array_to_image(big, "mono8", 3.0, "l"))
            t1 = time.monotonic()
            d_none = pair(4.0)  # no mask comes: published unmasked after the bounded wait, counted
            t2 = time.monotonic()
            wrong = ma.array_to_image(np.zeros((h, w + 3), np.uint8), "mono8", 5.0, "l")
            d_wrong = pair(5.0, wrong)  # a mask of another size: dropped (invalid), the pair published unmasked
            assert ros.spin_until(lambda: _drops(diags, "depth_node").get("drops_no_mask", 0) >= 2, 5, proc), _drops(
                diags, "depth_node"
            )
            ros.spin_until(lambda: False, 0.3)  # a late mask of 4.0 or 5.0 would show up here
        drops = _drops(diags, "depth_node")
        assert drops["drops_no_mask"] == 2 and drops["drops_invalid"] >= 1, drops
        assert t2 - t1 >= 0.45, t2 - t1  # the pair without a mask waited for it (MASK_WAIT_S)
        # /stereo/instrument_mask: with every masked depth, its header, 255 exactly on the mask
        assert set(masks) == {2.0, 3.0}, sorted(masks)
        for s, m, d in ((2.0, mask, d_mask), (3.0, expect_big, d_big)):
            mm = masks[s]
            assert mm.encoding == "mono8" and mm.header == depth[s].header
            a = ma.image_to_array(mm)
            assert set(np.unique(a)) <= {0, 255} and np.array_equal(a == 255, m)
            # NaN exactly on the masked pixels: the unmasked depth of the same pair elsewhere
            assert np.isnan(d[m]).all()
            np.testing.assert_array_equal(d[~m], d_none[~m])
        assert np.isfinite(d_none[mask]).mean() > 0.9  # there is depth to mask there
        np.testing.assert_array_equal(d_wrong, d_none)
        text = log_text(tmp_path, "depth")
        assert "no instrument mask of its stamp" in text and "instrument mask is 163x128" in text, text[-3000:]
    finally:
        ros.close()


@pytest.mark.timeout(120)
def test_fusion_node_fuses_nothing_from_masked_pixels(instruments_bag, tmp_path):
    from sensor_msgs.msg import PointCloud2

    import msg_adapters as ma
    from helpers.ros import fed_fusion_node
    from lapnav_ros.qos import RELIABLE_QOS
    from lapnav_ros.sequence import sequence_info

    cam = sequence_info(instruments_bag).camera
    params = ("autosave_period:=0.0", "surfels_period:=0.3", "diagnostics_period:=0.5", "track_images:=false")
    with fed_fusion_node(instruments_bag, tmp_path, tmp_path / "map", *params, masks=True) as (io, p, frames):
        ros = io.ros
        clouds = []
        ros.node.create_subscription(PointCloud2, "/lapnav/surfels", clouds.append, RELIABLE_QOS)

        def posed(stamp):
            return any(abs(ma.stamp_to_sec(m.header.stamp) - stamp) < 1e-6 for m in io.poses)

        def feed(fr, stamp, mask):
            for _ in range(3):
                io.frame(fr, stamp, mask=mask)
                if ros.spin_until(lambda: posed(stamp), 10, p):
                    return True
            return False

        # the first frame initialises the map: every valid pixel becomes a surfel but the masked ones
        f0 = frames[0]
        assert f0.gt_instrument_mask.mean() > 0.05 and np.isfinite(f0.gt_depth[f0.gt_instrument_mask]).all()
        assert feed(f0, f0.stamp, f0.gt_instrument_mask), log_text(tmp_path, "fusion")[-3000:]
        n0 = len(clouds)
        assert ros.spin_until(lambda: len(clouds) > n0, 5, p), "no /lapnav/surfels"
        xyz = ma.pointcloud_to_xyz(clouds[-1]).astype(np.float64)  # map = the first camera's frame
        u = np.round(cam.left.K[0, 0] * xyz[:, 0] / xyz[:, 2] + cam.left.K[0, 2]).astype(int)
        v = np.round(cam.left.K[1, 1] * xyz[:, 1] / xyz[:, 2] + cam.left.K[1, 2]).astype(int)
        inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        assert inside.mean() > 0.99 and len(xyz) > 0.5 * np.isfinite(f0.gt_depth).sum()
        assert not f0.gt_instrument_mask[v[inside], u[inside]].any(), "surfels from masked pixels"

        # a mask stream is seen: a frame whose mask does not come, or comes at a wrong size, is dropped, not fused
        f1, f2 = frames[1], frames[2]
        io.frame(f1, f1.stamp)
        io.frame(f2, f2.stamp, mask=np.zeros((7, 9), bool))
        assert ros.spin_until(lambda: _drops(io.diags, "fusion_node").get("drops_no_mask", 0) >= 2, 6, p), _drops(
            io.diags, "fusion_node"
        )
        assert not posed(f1.stamp) and not posed(f2.stamp)
        assert _drops(io.diags, "fusion_node").get("drops_invalid", 0) >= 1

        # a flight with its masks: tracked, and the map holds no instrument (nothing > 2 mm off the tissue)
        for fr in frames[3:12]:
            assert feed(fr, fr.stamp, fr.gt_instrument_mask), log_text(tmp_path, "fusion")[-3000:]
        n1 = len(clouds)
        assert ros.spin_until(lambda: len(clouds) > n1, 5, p)
        from scipy.spatial import cKDTree

        pts = ma.pointcloud_to_xyz(clouds[-1]).astype(np.float64)
        T0 = f0.gt_pose
        gt = sequence_info(instruments_bag).gt_points
        dist, _ = cKDTree(gt).query(pts @ T0[:3, :3].T + T0[:3, 3])
        assert (dist > 0.002).mean() <= 0.005, (dist > 0.002).mean()
    log = log_text(tmp_path, "fusion")
    assert "no instrument mask of its stamp" in log and "instrument mask is 9x7" in log, log[-3000:]


@pytest.mark.timeout(120)
def test_run_bag_live_ignores_the_instruments(instruments_bag, tmp_path):
    """Lock-step live run with the bag's exact masks: the map is the tissue alone and the trajectory as good as
    the in-process run with the same option (a live run differs by DDS timing only: lenient bounds)."""
    reports = {}
    for mode in ("in-process", "live"):
        out = tmp_path / mode
        args = ["run-bag", str(instruments_bag), "-o", str(out), "--instrument-mask", "ground_truth", "--no-rerun"]
        r = lapnav([*args, "--quiet", *(["--live"] if mode == "live" else [])], tmp_path, timeout=110)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        reports[mode] = json.loads((out / "report.json").read_text())
    off, live = reports["in-process"], reports["live"]
    print(
        "in-process / live: ate_mm",
        off["trajectory"]["ate_mm"],
        live["trajectory"]["ate_mm"],
        "outlier_ratio_2mm",
        off["reconstruction"]["outlier_ratio_2mm"],
        live["reconstruction"]["outlier_ratio_2mm"],
        "localization success",
        off["localization"]["success_rate"],
        live["localization"]["success_rate"],
    )
    assert live["config"]["mode"] == "live"
    assert live["trajectory"]["tracked_frames"] == live["trajectory"]["frames"] == off["trajectory"]["frames"]
    assert live["reconstruction"]["outlier_ratio_2mm"] <= 0.002, live["reconstruction"]
    assert live["trajectory"]["ate_mm"] <= 1.5 * off["trajectory"]["ate_mm"] + 0.05, (
        off["trajectory"],
        live["trajectory"],
    )
    assert live["localization"]["success_rate"] >= off["localization"]["success_rate"] - 0.2
    # report.json's instruments section, live from depth_node's stereo/instrument_mask: the exact masks came back
    # for every mapping frame (a frame without its mask would count as nothing masked)
    ins = live["instruments"]
    assert ins is not None and ins["frames"] == live["trajectory"]["frames"], ins
    assert ins["iou_mean"] >= 0.99 and ins["iou_p10"] >= 0.99 and ins["recall"] >= 0.99, ins
    logs = tmp_path / "live" / "logs"
    depth_log, fusion_log = (logs / "depth_node.log").read_text(), (logs / "fusion_node.log").read_text()
    assert "instrument masks from /ground_truth/instrument_mask" in depth_log
    assert "instrument mask" not in depth_log.replace("instrument masks from", "") + fusion_log  # none missing


def _depth_and_mask(tmp_path, params: list[str], left, right, cam, stamp: float):
    """A depth_node started with ``params`` ("name:=value"), fed one pair (and the camera's infos): its
    (depth, stereo/instrument_mask) arrays of ``stamp``."""
    return _depth_and_masks(tmp_path, params, [(left, right, stamp)], cam)[stamp]


def _depth_and_masks(tmp_path, params: list[str], pairs, cam) -> dict:
    """A depth_node started with ``params`` ("name:=value"), fed the camera's infos and ``pairs`` (left, right,
    stamp) one after the other, each when the previous one's depth came (re-sent when lost): {stamp: (depth,
    stereo/instrument_mask)} arrays, the last mask of each stamp (depth_node may send an early one first)."""
    from sensor_msgs.msg import Image

    import msg_adapters as ma
    from lapnav_ros.qos import SENSOR_QOS

    ros = RosTestNode()
    try:
        depth, masks = {}, {}
        n = ros.node
        n.create_subscription(
            Image, "/stereo/depth", lambda m: depth.__setitem__(ma.stamp_to_sec(m.header.stamp), m), SENSOR_QOS
        )
        n.create_subscription(
            Image,
            "/stereo/instrument_mask",
            lambda m: masks.__setitem__(ma.stamp_to_sec(m.header.stamp), m),
            SENSOR_QOS,
        )
        pl, pr, il, ir = ros.stereo_publishers("image_rect")
        cmd = ["depth_node", "--ros-args", *[a for p in [*params, "search_track:=false"] for a in ("-p", p)]]
        with node_process(cmd, tmp_path, "depth") as proc:
            assert ros.spin_until(lambda: pl.get_subscription_count() > 0, 60, proc), log_text(tmp_path, "depth")
            ros.spin_until(lambda: False, 0.5)
            for _ in range(3):
                il.publish(ma.model_to_camera_info(cam.left, 1.0))
                ir.publish(ma.model_to_camera_info(cam.right, 1.0))
                ros.spin_until(lambda: False, 0.2)
            for left, right, stamp in pairs:
                for _ in range(5):  # best effort: re-sent when lost
                    pl.publish(ma.array_to_image(left, "rgb8", stamp, "l"))
                    pr.publish(ma.array_to_image(right, "rgb8", stamp, "r"))
                    if ros.spin_until(lambda: stamp in depth and stamp in masks, 10, proc):
                        break
                assert stamp in depth and stamp in masks, log_text(tmp_path, "depth")[-3000:]
                ros.spin_until(lambda: False, 0.1)  # the full mask, when an early one came first
        return {s: (ma.image_to_array(depth[s]), ma.image_to_array(masks[s])) for _, _, s in pairs}
    finally:
        ros.close()


@pytest.mark.timeout(90)
def test_depth_node_static_mask(tmp_path):
    """depth_node's static_mask (a fixed image: a console's status bar) without a mask topic: every pair's depth is
    NaN there and stereo/instrument_mask carries it."""
    import cv2

    left, right = textured_pair()
    h, w = left.shape[:2]
    bar = np.zeros((h, w), np.uint8)
    bar[h - 12 :] = 255
    path = tmp_path / "bar.png"
    cv2.imwrite(str(path), bar)
    d, m = _depth_and_mask(tmp_path, [f"static_mask:={path}"], left, right, node_camera(), 2.0)
    assert (m[h - 12 :] == 255).all() and (m[: h - 12] == 0).all()
    assert np.isnan(d[h - 12 :]).all() and np.isfinite(d[: h - 12]).mean() > 0.3
    # nan_on_instruments false: the same mask, the depth there published as measured (flagged by the mask alone)
    d2, m2 = _depth_and_mask(
        tmp_path, [f"static_mask:={path}", "nan_on_instruments:=false"], left, right, node_camera(), 3.0
    )
    assert (m2 == m).all() and np.isfinite(d2[h - 12 :]).mean() > 0.3


@pytest.mark.timeout(90)
def test_depth_node_computes_the_mask(tmp_path):
    """depth_node's compute_instrument_mask: stereo/instrument_mask of a simulated pair with two instruments
    matches the exact mask (IoU >= 0.9), and the depth is NaN there."""
    from lapnav.sim import SimConfig, simulate

    seq = simulate(SimConfig(width=320, height=256, frames=2, motion="follow", seed=2, instruments=2))
    fr = seq.frames[1]
    d, m = _depth_and_mask(tmp_path, ["compute_instrument_mask:=true"], fr.left, fr.right, seq.camera, 3.0)
    m = m > 0
    gt = fr.gt_instrument_mask
    assert gt.mean() > 0.03 and (m & gt).sum() / (m | gt).sum() >= 0.9
    assert np.isnan(d[m]).all()


@pytest.mark.timeout(120)
def test_depth_node_detects_overlays(tmp_path):
    """depth_node's detect_overlays: eight pairs of a flight with a console's overlays burned in (the same pixels
    in both views): every pair gets its stereo/instrument_mask, and once the overlays have stayed a few frames
    the mask covers them (IoU >= 0.7) and no depth is published there."""
    from lapnav.sim import SimConfig, simulate
    from lapnav.sim.overlays import burn_overlays

    seq = simulate(SimConfig(width=320, height=256, frames=8, motion="follow", seed=2))
    pairs, gts = [], {}
    for i, fr in enumerate(seq.frames):
        stamp = 2.0 + i * 0.0625  # (exact in ns and in binary: the dict keys)
        left, gts[stamp] = burn_overlays(fr.left, i / 15)
        pairs.append((left, burn_overlays(fr.right, i / 15)[0], stamp))
    got = _depth_and_masks(tmp_path, ["detect_overlays:=true"], pairs, seq.camera)
    for stamp, gt in list(gts.items())[6:]:
        d, m = got[stamp][0], got[stamp][1] > 0
        assert (m & gt).sum() / (m | gt).sum() >= 0.7, stamp
        assert np.isnan(d[m]).all() and np.isfinite(d[~m]).mean() > 0.5
