"""Data safety under faults (issue 13): kill -9 at every step of the write paths, crashes between the two renames
of a directory swap, concurrent save + reload, camera_info glitches, corrupt files. After each fault the last good
artefact (or the new one) loads, and the next start leaves no temporary behind. The 200-injection run is
bench/bench_faults.py."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from helpers.maps import small_map
from lapnav.camera import StereoCamera
from lapnav.errors import MapFormatError
from lapnav.mapdir import read_map, write_map

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(300)


def leftovers(path: Path) -> list[Path]:
    """Temporaries of ``path`` beside it (.NAME.tmp-*, .new-*, .old-*, .part...)."""
    return sorted(p for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def load_localizer(path, cfg, desc=None, notes=None):
    """Localizer.load, collecting its notes (before issue 13 it had no ``log``: these tests then show the old
    behaviour instead of failing on the signature)."""
    import inspect

    from lapnav.localization import Localizer

    if "log" in inspect.signature(Localizer.load).parameters:
        return Localizer.load(path, cfg, desc, log=(notes if notes is not None else []).append)
    return Localizer.load(path, cfg, desc)


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


CRASH_AT_STEP = """
import os, sys
sys.path.insert(0, {test!r})
from lapnav import durable
from lapnav.mapdir import write_map
from helpers.maps import small_map
durable.fault_hook = lambda s: os._exit(9) if s == {step!r} else None
write_map({path!r}, small_map(80, seed=1))
"""


# ---------------------------------------------------------------- case 4: a crash at each step of the map swap
@pytest.mark.parametrize("step", ["built", "ready", "between-renames", "swapped"])
def test_crash_at_each_step_of_the_map_swap(step, tmp_path):
    path = tmp_path / "map"
    write_map(path, small_map(50))
    r = subprocess.run(
        [sys.executable, "-c", CRASH_AT_STEP.format(test=str(ROOT / "test"), step=step, path=str(path))],
        env=env(),
        timeout=120,
    )
    assert r.returncode == 9  # it really died at that step
    m = read_map(path)  # a reader alone recovers (case 4's "no such map")
    assert m.num_surfels in (50, 80)
    if step == "swapped":
        assert m.num_surfels == 80
    write_map(path, small_map(60, seed=2))  # the next start of a writer cleans up
    assert read_map(path).num_surfels == 60
    assert not leftovers(path), leftovers(path)


def test_state_between_the_two_renames_is_recovered(tmp_path):
    """Exactly what a kill between the two renames leaves: only .map.old-* and a .map.tmp-*."""
    path = tmp_path / "map"
    write_map(path, small_map(50))
    pid = dead_pid()
    os.rename(path, tmp_path / f".map.old-{pid}-{time.time_ns()}")
    half = tmp_path / f".map.tmp-{pid}-{time.time_ns()}"
    half.mkdir()
    (half / "surfels.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n")
    assert read_map(path).num_surfels == 50  # the previous map is back in place
    assert (path / "manifest.json").is_file()
    write_map(path, small_map(60))  # the next writer start
    assert not leftovers(path), leftovers(path)  # and the temporaries are gone


def test_leftovers_of_a_live_writer_are_kept(tmp_path):
    path = tmp_path / "map"
    write_map(path, small_map(50))
    mine = tmp_path / f".map.tmp-{os.getpid()}-{time.time_ns()}"
    mine.mkdir()
    write_map(path, small_map(60))
    assert mine.is_dir()  # never delete what a running writer is building


# ---------------------------------------------------------------- kill -9 at random points (CI-size sample)
WRITER_LOOP = """
import sys
sys.path.insert(0, {test!r})
from pathlib import Path
from lapnav.mapdir import write_map
from helpers.maps import small_map
from lapnav_ros.sequence import write_sequence_bag
from lapnav.sim import SimConfig, simulate
kind, path = {kind!r}, Path({path!r})
if kind == "bag":
    seq = simulate(SimConfig(width=96, height=80, frames=6, motion="follow", seed=5))
print("ready", flush=True)
i = 0
while True:
    i += 1
    if kind == "map":
        write_map(path, small_map(20000 + i, seed=i, kf=6))
    else:
        write_sequence_bag(path, seq.camera, seq.frames, seq.gt_points)
"""


def check_artefact(kind: str, path: Path) -> None:
    if kind == "map":
        assert read_map(path).num_surfels > 0
    else:
        from lapnav_ros.sequence import read_sequence

        assert len(list(read_sequence(path))) == 6


@pytest.mark.ros
@pytest.mark.parametrize("kind", ["map", "bag"])
def test_kill9_at_random_points(kind, tmp_path):
    rng = random.Random(13)
    path = tmp_path / kind
    for _ in range(2 if kind == "map" else 1):
        p = subprocess.Popen(
            [sys.executable, "-c", WRITER_LOOP.format(test=str(ROOT / "test"), kind=kind, path=str(path))],
            env=env(),
            stdout=subprocess.PIPE,
            text=True,
        )
        assert p.stdout.readline().strip() == "ready"
        if not path.exists():  # at least one whole version first
            t_end = time.monotonic() + 60
            while not path.exists() and time.monotonic() < t_end:
                time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 1.0))
        p.send_signal(signal.SIGKILL)
        p.wait()
        check_artefact(kind, path)  # a reader alone finds a whole artefact
        if kind == "map":  # the next writer start cleans up
            write_map(path, small_map(10))
        else:
            from lapnav.sim import SimConfig, simulate
            from lapnav_ros.sequence import write_sequence_bag

            seq = simulate(SimConfig(width=96, height=80, frames=6, motion="follow", seed=5))
            write_sequence_bag(path, seq.camera, seq.frames, seq.gt_points)
        check_artefact(kind, path)
        assert not leftovers(path), leftovers(path)


# ---------------------------------------------------------------- case 6: save and reload at once, one directory
def saver_for(cfg, desc=None):
    """save(path, map): what fusion_node's save does (the map published with its database); before issue 13
    (kept so these tests show the old behaviour): write the map, then build its database in place."""
    from lapnav.localization import build_database

    try:
        from lapnav.localization import map_finalizer
    except ImportError:
        return lambda path, m: build_database(write_map(path, m), cfg, desc, force=True)
    fin = map_finalizer(cfg, desc)
    return lambda path, m: write_map(path, m, finalize=fin)


@pytest.fixture(scope="module")
def loc_map(tmp_path_factory):
    from helpers import tissue as S
    from lapnav.localization import LocalizationConfig
    from lapnav.localization.reference_map import map_from_ground_truth

    cam, frames = S.sequence("loop", 8, 3, scene=S.Scene(3))
    m = map_from_ground_truth(cam, frames)
    cfg = LocalizationConfig(retrieval_rotations=2, features="orb")
    path = tmp_path_factory.mktemp("loc") / "map"
    saver_for(cfg)(path, m)
    return path, m, cfg, frames


def test_concurrent_save_and_load_of_one_map(loc_map, tmp_path):
    from lapnav.localization.descriptor import StudentDescriptor

    src, m, cfg, _frames = loc_map
    path = tmp_path / "map"
    shutil.copytree(src, path)
    desc = StudentDescriptor.load(cfg.descriptor_weights, cfg.device, cfg.retrieval_grid)
    save = saver_for(cfg, desc)
    stop, saves, errors = threading.Event(), [0], []

    def saver():
        while not stop.is_set():
            save(path, m)
            saves[0] += 1

    t = threading.Thread(target=saver)
    t.start()
    loads, notes = 0, []
    try:
        t_end = time.monotonic() + 4
        while time.monotonic() < t_end or saves[0] < 2:
            try:
                load_localizer(path, cfg, desc, notes)
                loads += 1
            except (MapFormatError, OSError) as e:
                errors.append(str(e))
    finally:
        stop.set()
        t.join()
    assert saves[0] >= 2 and loads >= 3
    assert not errors, errors[:3]
    assert not notes, notes[:3]  # the database saved with the map was always up to date
    assert not leftovers(path)


# ---------------------------------------------------------------- case 5 (+6): the node keeps its map
@pytest.mark.ros
def test_failed_reload_keeps_serving_and_reload_during_saves(loc_map, tmp_path):
    from std_srvs.srv import Trigger

    import msg_adapters as ma
    from helpers.ros import RosTestNode, log_text, node_process
    from lapnav_interfaces.srv import Localize

    src, m, cfg, frames = loc_map
    path = tmp_path / "map"
    shutil.copytree(src, path)
    params = tmp_path / "loc.yaml"
    params.write_text(
        "localization_node:\n  ros__parameters:\n    retrieval_rotations: 2\n    features: orb\n"
        f'    map_dir: "{path}"\n'
    )
    ros = RosTestNode()
    try:
        cli = ros.node.create_client(Localize, "/localize")
        reload_ = ros.node.create_client(Trigger, "/lapnav/reload_map")
        req = Localize.Request()
        req.image = ma.array_to_image(frames[3].left, "rgb8")
        with node_process(["localization_node", "--ros-args", "--params-file", str(params)], tmp_path, "loc") as p:
            assert ros.spin_until(lambda: cli.service_is_ready() and reload_.service_is_ready(), 90, p)
            assert ros.call(cli, req, 60).success
            # reloads while another process-like writer saves the same directory (run_graph.sh's default)
            stop = threading.Event()
            save = saver_for(cfg)

            def saver():
                while not stop.is_set():
                    save(path, m)

            t = threading.Thread(target=saver)
            t.start()
            try:
                answers = [ros.call(reload_, Trigger.Request(), 60) for _ in range(4)]
            finally:
                stop.set()
                t.join()
            assert all(a.success for a in answers), [a.message for a in answers]
            # a corrupt map: the reload fails, says why, and the previous map is still served
            (path / "manifest.json").write_text("{corrupt")
            a = ros.call(reload_, Trigger.Request(), 60)
            assert not a.success and "still serving the previous map" in a.message, a.message
            r = ros.call(cli, req, 60)
            assert "no map loaded" not in r.message and r.success, r.message
            assert p.poll() is None
        assert "reload failed" in log_text(tmp_path, "loc")
    finally:
        ros.close()


# ---------------------------------------------------------------- case 1: camera_info glitches
def _info(cam, **edit):
    import msg_adapters as ma

    msg = ma.model_to_camera_info(cam.left, 1.0)
    k = list(msg.k)
    for name, v in edit.items():
        k[{"fx": 0, "cx": 2, "fy": 4, "cy": 5}[name]] = v
    msg.k = k
    p = list(msg.p)
    for name, v in edit.items():
        p[{"fx": 0, "cx": 2, "fy": 5, "cy": 6}[name]] = v
    msg.p = p
    return msg


@pytest.mark.ros
def test_camera_info_glitch_is_dropped_and_a_change_needs_n_messages():
    import msg_adapters as ma
    from lapnav_ros.nodes.camera_cache import CameraInfoCache

    cam = StereoCamera.rectified(64, 48, 60.0, 60.0, 32, 24, 0.004)
    with pytest.raises(ma.CameraInfoError, match="principal point"):
        ma.camera_info_to_model(_info(cam, cx=float("nan")))  # case 9: named for what it is
    dropped = []
    c = CameraInfoCache(need_right=False, confirm=3, on_drop=lambda what, why: dropped.append(why))
    c.set_left(_info(cam))
    assert c.camera() is not None and c.version == 1
    c.set_left(_info(cam, cx=float("nan")))  # the glitch of case 1
    c.set_left(_info(cam))  # then the unchanged calibration
    assert c.camera().fx == 60.0 and c.version == 1  # nothing changed: the map is kept
    assert dropped and "principal point" in dropped[0]
    other = _info(cam, fx=70.0, fy=70.0)
    c.set_left(other)
    c.set_left(other)
    assert c.camera().fx == 60.0 and c.version == 1  # 2 of 3: not yet
    c.set_left(other)
    assert c.camera().fx == 70.0 and c.version == 2  # a genuine change after 3
    c.set_left(_info(cam))  # one odd message back is not a change
    assert c.camera().fx == 70.0


@pytest.mark.ros
def test_cache_default_drops_malformed_camera_info():
    """Default construction (rectify_node, depth_node): a malformed message never replaces a good one."""
    from lapnav_ros.nodes.camera_cache import CameraInfoCache

    cam = StereoCamera.rectified(64, 48, 60.0, 60.0, 32, 24, 0.004)
    c = CameraInfoCache(need_right=False)
    c.set_left(_info(cam))
    v = c.version if c.camera() is not None else None
    c.set_left(_info(cam, cx=float("nan")))
    assert c.camera() is not None and c.version == v


@pytest.mark.ros
def test_fusion_node_glitch_keeps_map_and_camera_change_keeps_previous(sim_bag, tmp_path):
    """Case 1 end to end: fusion_node gets frames, one NaN-cx camera_info, the good one again, more frames: the
    saved map still holds the first frames. A genuine change (N messages) saves the old map under its own name."""
    from sensor_msgs.msg import CameraInfo, Image
    from std_srvs.srv import Trigger

    import msg_adapters as ma
    from helpers.ros import RosTestNode, log_text, node_process
    from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS
    from lapnav_ros.sequence import read_sequence, sequence_info

    info = sequence_info(sim_bag)
    cam = info.camera
    frames = [f for f in read_sequence(sim_bag)][:14]
    map_dir = tmp_path / "map"
    ros = RosTestNode()
    try:
        pd = ros.node.create_publisher(Image, "/stereo/depth", SENSOR_QOS)
        pi = ros.node.create_publisher(Image, "/stereo/left/image_rect", SENSOR_QOS)
        pc = ros.node.create_publisher(CameraInfo, "/stereo/left/camera_info", RELIABLE_QOS)
        save = ros.node.create_client(Trigger, "/lapnav/save_map")
        poses = []
        from geometry_msgs.msg import PoseStamped

        ros.node.create_subscription(PoseStamped, "/lapnav/pose", poses.append, RELIABLE_QOS)
        cmd = [
            "fusion_node",
            "--ros-args",
            "-p",
            f"map_dir:={map_dir}",
            "-p",
            "autosave_period:=0.0",
            "-p",
            "camera_change_messages:=3",
            "-p",
            "save_database:=false",
        ]
        with node_process(cmd, tmp_path, "fusion") as p:
            assert ros.spin_until(
                lambda: pd.get_subscription_count() > 0 and pc.get_subscription_count() > 0 and save.service_is_ready(),
                90,
                p,
            )
            ros.spin_until(lambda: False, 0.5)
            good = ma.model_to_camera_info(cam.left, 0.0)

            def feed(fr):
                n = len(poses)
                for _ in range(3):  # best effort: retry until a pose comes
                    pd.publish(ma.array_to_image(fr.gt_depth.astype(np.float32), "32FC1", fr.stamp, "l"))
                    pi.publish(ma.array_to_image(fr.left, "rgb8", fr.stamp, "l"))
                    if ros.spin_until(lambda: len(poses) > n, 10, p):
                        return

            for _ in range(2):
                pc.publish(good)
                ros.spin_until(lambda: False, 0.1)
            for fr in frames[:7]:
                feed(fr)
            bad = ma.model_to_camera_info(cam.left, 0.0)
            k = list(bad.k)
            k[2] = float("nan")
            bad.k = k
            pc.publish(bad)  # the glitch
            ros.spin_until(lambda: False, 0.2)
            pc.publish(good)  # then the unchanged calibration
            ros.spin_until(lambda: False, 0.2)
            for fr in frames[7:]:
                feed(fr)
            assert ros.call(save, Trigger.Request(), 60).success
            kept = read_map(map_dir, load_images=False)
            first = min(k.stamp for k in kept.keyframes)
            assert first == pytest.approx(frames[0].stamp, abs=1e-6), "the glitch re-initialised the map"
            n_before = kept.num_surfels
            # a genuine change of camera: 3 consistent messages, then a frame
            changed = ma.model_to_camera_info(cam.left, 0.0)
            k, pp = list(changed.k), list(changed.p)
            k[0] *= 1.1
            pp[0] *= 1.1
            changed.k, changed.p = k, pp
            for _ in range(3):
                pc.publish(changed)
                ros.spin_until(lambda: False, 0.2)
            for fr in frames[:2]:
                feed(fr)
            ros.spin_until(lambda: False, 0.5)
            assert p.poll() is None
        archived = sorted(tmp_path.glob("map-camera*"))
        assert len(archived) == 1, list(tmp_path.iterdir())
        old = read_map(archived[0], load_images=False)
        assert old.num_surfels >= n_before and min(k.stamp for k in old.keyframes) == pytest.approx(first)
        log = log_text(tmp_path, "fusion")
        assert "principal point" in log and "kept in" in log
    finally:
        ros.close()


# ---------------------------------------------------------------- case 2: a failed import keeps the old bag
@pytest.mark.ros
def test_failed_import_keeps_existing_bag(tmp_path, capsys):
    import cv2

    from lapnav.datasets.calibration_io import StereoCalibration, write_scared_calibration
    from lapnav_ros.cli.main import main
    from lapnav_ros.sequence import read_sequence

    w, h = 64, 48
    M = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    root = tmp_path / "seq"
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    write_scared_calibration(
        root / "endoscope_calibration.yaml",
        StereoCalibration(M, np.zeros(5), M, np.zeros(5), np.eye(3), np.array([-0.004, 0, 0])),
    )
    rng = np.random.default_rng(0)
    for i in range(4):
        for side in ("left", "right"):
            cv2.imwrite(str(root / side / f"{i:04d}.png"), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    out = tmp_path / "bag"
    assert main(["import-folder", str(root), "-o", str(out), "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    (root / "right" / "0002.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")  # fails part-way
    capsys.readouterr()
    assert main(["import-folder", str(root), "-o", str(out), "--quiet"]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert len(list(read_sequence(out))) == 4
    assert not leftovers(out)


# ---------------------------------------------------------------- cases 3, 7, 9: run-bag result directories
@pytest.fixture(scope="module")
def run_dir(sim_bag, tmp_path_factory):
    from lapnav_ros.cli.main import main

    out = tmp_path_factory.mktemp("rb") / "out"
    assert main(["run-bag", str(sim_bag), "-o", str(out), "--max-frames", "12", "--depth-source", "ground_truth"]) == 0
    return out


@pytest.mark.ros
def test_failed_run_bag_keeps_the_previous_result(run_dir, sim_bag, tmp_path, monkeypatch, capsys):
    from lapnav.pipeline import MappingPipeline
    from lapnav_ros.cli.main import main

    out = tmp_path / "out"
    shutil.copytree(run_dir, out)
    before = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert (out / "run.rrd").is_file()
    real, calls = MappingPipeline.process, [0]

    def failing(self, frame):
        calls[0] += 1
        if calls[0] > 3:
            raise OSError(28, "No space left on device")
        return real(self, frame)

    monkeypatch.setattr(MappingPipeline, "process", failing)
    capsys.readouterr()
    assert main(["run-bag", str(sim_bag), "-o", str(out), "--max-frames", "12", "--depth-source", "ground_truth"]) == 2
    err = capsys.readouterr().err
    after = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # nothing replaced by the failed run
    assert not leftovers(out)
    assert str(sim_bag) in err and "No space left" in err  # case 9: names the file
    monkeypatch.setattr(MappingPipeline, "process", real)
    assert (
        main(
            [
                "run-bag",
                str(sim_bag),
                "-o",
                str(out),
                "--max-frames",
                "12",
                "--depth-source",
                "ground_truth",
                "--no-rerun",
            ]
        )
        == 0
    )
    assert not (out / "run.rrd").exists()  # no stale recording
    assert (out / "report.json").is_file() and (out / "outputs.mcap").stat().st_size > 1000
    # a directory that is not a run-bag result is refused without --overwrite
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    assert main(["run-bag", str(sim_bag), "-o", str(other), "--max-frames", "4"]) == 2
    assert (other / "keep.txt").read_text() == "mine"


def _snapshot(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(d.rglob("*"))}


@pytest.mark.ros
def test_run_bag_map_loads_read_only_without_writing(run_dir, tmp_path):
    from lapnav_ros.node_params import load_stage_config

    cfg = load_stage_config("localization_node")
    ro = tmp_path / "ro"
    shutil.copytree(run_dir / "map", ro / "map")
    before = _snapshot(ro)
    notes = []
    for p in [ro, *ro.rglob("*")]:
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    try:
        loc = load_localizer(ro / "map", cfg, None, notes)
        assert loc.db.num_frames > 0
    finally:
        for p in [ro, *ro.rglob("*")]:
            p.chmod(p.stat().st_mode | stat.S_IWUSR)
    assert not notes, notes  # the database saved with the map is up to date (case 7)
    assert _snapshot(ro) == before  # loading wrote nothing (checked this way also as root)


# ---------------------------------------------------------------- case 8: corruption is noticed
@pytest.mark.ros
def test_corrupt_bag_chunk_is_caught_by_crc(sim_bag, tmp_path, capsys):
    from lapnav_ros import bags
    from lapnav_ros.cli.main import main

    bag = tmp_path / "bag"
    shutil.copytree(sim_bag, bag)
    mcap = next(bag.glob("*.mcap"))
    if hasattr(bags, "add_chunk_crcs"):
        assert bags.add_chunk_crcs(mcap) == 0  # every chunk already carries its CRC
    data = bytearray(mcap.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 4096] = np.random.default_rng(8).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    mcap.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["eval-depth", str(bag), "--backend", "sgbm", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "corrupt" in err and str(bag) in err, err


def test_garbage_database_is_rebuilt_with_a_clear_message(loc_map, tmp_path):
    from lapnav.localization import load_database

    src, _m, cfg, _f = loc_map
    path = tmp_path / "map"
    shutil.copytree(src, path)
    (path / "localization" / "database.npz").write_bytes(os.urandom(5000))
    with pytest.raises(MapFormatError) as e:
        load_database(path)
    assert "corrupt" in str(e.value) and "allow_pickle" not in str(e.value)
    notes = []
    loc = load_localizer(path, cfg, None, notes)  # rebuilt (in memory) and says so
    assert loc.db.num_frames > 0 and notes and "corrupt" in notes[0]


@pytest.mark.ros
def test_existing_outputs_are_refused_without_overwrite(loc_map, sim_bag, tmp_path, capsys):
    from lapnav_ros.cli.main import main

    out = tmp_path / "res.json"
    out.write_text('{"mine": 1}')
    capsys.readouterr()
    assert main(["eval-depth", str(sim_bag), "--json", str(out), "--quiet", "--max-frames", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0] and out.read_text() == '{"mine": 1}'
    lo = tmp_path / "lo"
    lo.mkdir()
    (lo / "report.json").write_text("{}")
    assert main(["localize-bag", str(loc_map[0]), str(sim_bag), "-o", str(lo)]) == 2
    assert "--overwrite" in capsys.readouterr().err and (lo / "report.json").read_text() == "{}"
    assert main(["eval-depth", str(sim_bag), "--json", str(out), "--quiet", "--max-frames", "1", "--overwrite"]) == 0
    assert "depth" in json.loads(out.read_text())


def test_a_save_keeps_the_map_on_disk_only_when_it_would_be_lost(tmp_path):
    """fusion_node's save: its own map pruned a little between autosaves replaces the one on disk (no copy per
    autosave: a long run would fill the disk); shrunk by more than map_shrink_kept, or a map it did not write, or
    after /lapnav/reset, the one on disk is copied aside first."""
    from types import SimpleNamespace

    from helpers.maps import small_map
    from lapnav.mapdir import write_map
    from lapnav_ros.node_params import FusionNodeConfig
    from lapnav_ros.nodes.fusion_node import FusionNode

    dest = tmp_path / "map"
    write_map(dest, small_map(1000))
    warned = []
    node = SimpleNamespace(
        node_cfg=FusionNodeConfig(map_dir=str(dest)),
        _disk_map_ours=True,
        get_logger=lambda: SimpleNamespace(warning=warned.append),
    )
    keep = FusionNode._keep_disk_map_if_needed
    kept = lambda: sorted(p.name for p in tmp_path.glob("map-previous-*"))  # noqa: E731
    keep(node, dest, 990)  # pruned 1 %: replaced
    keep(node, dest, 1000)
    assert kept() == [] and warned == []
    keep(node, dest, 900)  # 10 % smaller: kept
    assert len(kept()) == 1 and "1000 surfels, the new map 900" in warned[-1]
    node._disk_map_ours = False  # not this node's (or reset since): kept even when the new map is larger
    keep(node, dest, 5000)
    assert len(kept()) == 2
    node._disk_map_ours, node.node_cfg = True, FusionNodeConfig(map_dir=str(dest), map_shrink_kept=0.0)
    keep(node, dest, 999)  # tolerance 0: any shrink keeps the old map
    assert len(kept()) == 3
