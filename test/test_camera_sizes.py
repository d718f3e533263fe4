"""The camera-size matrix (issue 26): short flights at 320x256, 640x512 and 1280x1024, procedural and (with
../shared/data) SCARED real texture, through the in-process run-bag, the live graph lock-step and in real time,
and /localize with and without a camera_info. Every cell checks what a user gets against ground truth: the
held-back frames' localization recall at (2 mm, 1.5 deg), the tracked share of the mapping frames, and that the
map records the user's camera (not fusion's working grid)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from helpers.ros import RosTestNode, lapnav, node_process

pytestmark = [pytest.mark.ros, pytest.mark.timeout(900)]

SIZES = [(320, 256), (640, 512), (1280, 1024)]
SCARED = Path(os.environ.get("LAPNAV_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
SCARED = SCARED / "scared_d1k2"
FRAMES = 20  # 14 mapping frames, 6 held back
# the real-time cells replay 3 s (31 mapping frames): on 20 frames (1.3 s at 15 fps) one stall of a busy CI
# machine (0.7 s) decided the cell (a CI run posed 5 of 14)
FRAMES_REALTIME = 45


def _bag(root: Path, size, texture: str, frames: int = FRAMES) -> Path:
    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    if texture == "real" and not SCARED.is_dir():
        pytest.skip(f"real texture needs {SCARED} (set LAPNAV_SHARED_DATA)")
    kw = {"scene_from": str(SCARED)} if texture == "real" else {}
    seq = simulate(SimConfig(width=size[0], height=size[1], frames=frames, motion="follow", seed=4, **kw))
    out = root / f"{texture}_{size[0]}_{frames}"
    write_sequence_bag(out, seq.camera, seq.frames, seq.gt_points)
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("sizes")
    cache = {}

    def get(size, texture, frames=FRAMES):
        if (size, texture, frames) not in cache:
            cache[(size, texture, frames)] = _bag(root, size, texture, frames)
        return cache[(size, texture, frames)]

    return get


@pytest.fixture(scope="module")
def in_process(bags, tmp_path_factory):
    """The in-process run of a cell (once per module: the /localize cells use its map)."""
    done = {}

    def get(size, texture):
        if (size, texture) not in done:
            out = tmp_path_factory.mktemp(f"run_{texture}_{size[0]}") / "out"
            r = lapnav(["run-bag", str(bags(size, texture)), "-o", str(out), "--quiet"], out.parent)
            assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
            done[(size, texture)] = out
        return done[(size, texture)]

    return get


def _check(out: Path, size, min_tracked: float = 1.0, runs=None) -> dict:
    rep = json.loads((out / "report.json").read_text())
    tr, loc = rep["trajectory"], rep["localization"]
    # on failure: the live run's drops and latencies too (which frames a busy machine lost, and where), and the
    # earlier runs' figures where the run was repeated
    assert tr["tracked_frames"] >= min_tracked * tr["frames"], {**tr, "live": rep.get("live"), "runs": runs}
    assert tr["ate_mm"] < 0.5, tr
    assert loc["queries"] >= 5 and loc["recall_2mm_1.5deg"] >= 0.95, loc
    man = json.loads((out / "map" / "manifest.json").read_text())
    cam = man["camera"]["left"]
    assert (cam["width"], cam["height"]) == tuple(size), "the map must record the camera, not the working grid"
    assert man["grid"]["width"] == size[0] // max(1, size[0] // 320)  # fusion's working_width 320
    return rep


@pytest.mark.parametrize("texture", ["procedural", "real"])
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_in_process(in_process, size, texture):
    _check(in_process(size, texture), size)


@pytest.mark.parametrize(
    "size,texture", [(SIZES[0], "procedural"), (SIZES[1], "real"), (SIZES[2], "procedural")], ids=lambda v: str(v)
)
def test_live_lockstep(bags, tmp_path, size, texture):
    out = tmp_path / "live"
    r = lapnav(["run-bag", str(bags(size, texture)), "-o", str(out), "--live", "--quiet"], tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    _check(out, size)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_live_realtime(bags, tmp_path, size):
    """The camera does not wait: on 2 busy cores not every frame gets a pose, but at least half do and the map
    localizes the held-back frames as well as in-process.

    A 3 s run at the camera's rate measures the host of that moment as much as the graph: on a shared machine that
    slowed ~1.7x for a while (fusion_node's CPU per frame 110 ms against its usual 64) 13 of 32 frames got a pose,
    where every frame gets one otherwise (32 of 32, p50 latency ~19 ms). So a run that falls short is run once more
    and both must fall short to fail; each run's figures are in the failure message."""
    bag = bags(size, "procedural", FRAMES_REALTIME)
    runs = []
    for attempt in range(2):
        out = tmp_path / f"rt{attempt}"
        r = lapnav(["run-bag", str(bag), "-o", str(out), "--live", "--realtime", "--quiet"], tmp_path)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        rep = json.loads((out / "report.json").read_text())
        tr, live = rep["trajectory"], rep["live"]
        runs.append({k: tr[k] for k in ("tracked_frames", "frames")} | {k: live[k] for k in ("poses_out", "frames_in")})
        runs[-1]["cpu_ms_per_frame"] = live["cpu_ms_per_frame"]
        if tr["tracked_frames"] >= 0.5 * tr["frames"] and live["poses_out"] >= 0.5 * live["frames_in"]:
            break
    rep = _check(out, size, min_tracked=0.5, runs=runs)  # both runs short: a failure
    assert rep["live"]["poses_out"] >= 0.5 * rep["live"]["frames_in"], runs


@pytest.mark.parametrize(
    "size,texture", [(SIZES[0], "procedural"), (SIZES[1], "real"), (SIZES[2], "procedural")], ids=lambda v: str(v)
)
def test_localize_service_with_and_without_camera_info(bags, in_process, tmp_path, size, texture):
    """localization_node on the in-process map: the held-back frames at the camera's own size with an all-zero
    camera_info ("the map's camera, rectified"), decimated to the working grid without one, and at the camera's
    size with its camera_info are all posed within (2 mm, 1.5 deg); a size it cannot use gets a reason."""
    import msg_adapters as ma
    from lapnav.geometry import inv_T, rotation_angle
    from lapnav.pipeline import query_mask
    from lapnav.working_resolution import resize_frame
    from lapnav_interfaces.srv import Localize
    from lapnav_ros.sequence import read_sequence, sequence_info

    out = in_process(size, texture)
    bag = bags(size, texture)
    info = sequence_info(bag)
    T_world_map = np.asarray(json.loads((out / "map" / "manifest.json").read_text())["T_world_map"])
    is_query = query_mask(info.num_frames, 0.7)
    queries = [f for f in read_sequence(bag) if is_query[f.index]][:4]
    grid = (size[0] // max(1, size[0] // 320), size[1] // max(1, size[0] // 320))
    ros = RosTestNode()
    try:
        cli = ros.node.create_client(Localize, "/localize")
        cmd = ["localization_node", "--ros-args", "-p", f"map_dir:={out / 'map'}"]
        with node_process(cmd, tmp_path, "loc") as proc:
            assert ros.spin_until(cli.service_is_ready, 60, proc), "localization_node did not come up"
            for how in ("native, zero camera_info", "grid, no camera_info", "native + camera_info"):
                for fr in queries:
                    req = Localize.Request()
                    img = resize_frame(None, fr.left, grid)[1] if how.startswith("grid") else fr.left
                    req.image = ma.array_to_image(np.ascontiguousarray(img), None, ma.sec_to_stamp(fr.stamp))
                    if how.endswith("+ camera_info"):
                        req.camera_info = ma.model_to_camera_info(info.camera.left, ma.sec_to_stamp(fr.stamp))
                    r = ros.call(cli, req, 30.0)
                    assert r.success, (how, r.message)
                    E = inv_T(inv_T(T_world_map) @ fr.gt_pose) @ ma.pose_stamped_to_matrix(r.pose)
                    dt, dr = np.linalg.norm(E[:3, 3]), np.degrees(rotation_angle(E[:3, :3]))
                    assert dt < 2e-3 and dr < 1.5, (how, dt, dr)
            req = Localize.Request()
            req.image = ma.array_to_image(np.zeros((size[1] - 7, size[0] - 5, 3), np.uint8), "rgb8")
            r = ros.call(cli, req, 30.0)
            assert not r.success and f"{size[0]}x{size[1]}" in r.message and "camera_info" in r.message, r.message
            assert proc.poll() is None
    finally:
        ros.close()


def test_lockstep_moves_on_at_once_from_a_lost_frame(tmp_path):
    """A bag whose camera goes black for 20 frames (14 of them mapping frames, which fusion reports lost): lock-step
    does not wait on them (fusion_node says so on /lapnav/tracking), so the live run takes at most twice the
    in-process time plus the graph's start-up (~10 s here; it waited 10 s per lost frame before), and tracks the
    same frames."""
    import time

    from lapnav.sim import SimConfig, simulate
    from lapnav_ros.sequence import write_sequence_bag

    cfg = SimConfig(width=320, height=256, frames=40, motion="follow", seed=2, glitches=("blackout:8:20",))
    seq = simulate(cfg)
    bag = tmp_path / "gap"
    write_sequence_bag(bag, seq.camera, seq.frames, seq.gt_points)
    times, reps = {}, {}
    for mode, extra in (("in-process", []), ("lock-step", ["--live"])):
        t0 = time.monotonic()
        r = lapnav(["run-bag", str(bag), "-o", str(tmp_path / mode), "--quiet", *extra], tmp_path)
        times[mode] = time.monotonic() - t0
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        reps[mode] = json.loads((tmp_path / mode / "report.json").read_text())["trajectory"]
    lost = reps["in-process"]["frames"] - reps["in-process"]["tracked_frames"]
    assert lost >= 10, reps  # the blackout's mapping frames are lost
    assert reps["lock-step"]["tracked_frames"] == reps["in-process"]["tracked_frames"]
    assert times["lock-step"] <= 2 * times["in-process"] + 30.0, times
