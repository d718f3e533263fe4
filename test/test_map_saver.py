"""Saving off the hot path (issue 33): lapnav_ros.map_saver.MapSaver writes on its own thread (submit returns at
once however slow the disk), the newest snapshot wins, a failure is kept and reported until a write succeeds; and
fusion_node whose map cannot be written says so on /diagnostics (ERROR, within 2 s of the autosave), keeps
posing, and exits non-zero when its final save fails."""

from __future__ import annotations

import signal
import sys
import threading
import time

import pytest

from lapnav_ros.map_saver import MapSaver


def test_submit_returns_at_once_and_the_newest_snapshot_wins():
    written, gate = [], threading.Event()

    def write(snap):
        gate.wait(5)
        written.append(snap)
        return f"wrote {snap}"

    s = MapSaver(write, lambda *_: None, lambda *_: None)
    t0 = time.perf_counter()
    for i in range(5):
        s.submit(i)
        time.sleep(0.02)
    assert time.perf_counter() - t0 < 0.5  # never waits on the write
    gate.set()
    assert s.flush(5)
    s.close()
    assert written[0] == 0 and written[-1] == 4 and len(written) <= 3  # 1..3 were replaced while 0 was written


def test_a_failure_is_kept_until_a_write_succeeds():
    errors, fail = [], [True]

    def write(snap):
        if fail[0]:
            raise OSError(28, "No space left on device")
        return "ok"

    s = MapSaver(write, lambda *_: None, errors.append)
    s.submit(1)
    s.flush(5)
    s.submit(2)
    s.flush(5)
    assert s.error and "No space left" in s.error and s.failures == 2
    assert len(errors) == 1  # logged once per new reason
    fail[0] = False
    s.submit(3)
    s.flush(5)
    assert s.error is None and s.saves == 1
    s.close()


def test_the_writer_thread_runs_at_a_lower_priority_than_the_node():
    """The autosave builds the localization database (seconds of CPU): its thread is niced so that the tracking
    threads get the CPU first (autosave_nice); the calling thread keeps its priority."""
    import os

    seen = []

    def write(snap):
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return "ok"

    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    for nice, want in ((0, base), (5, min(19, base + 5)), (19, 19)):
        s = MapSaver(write, lambda *_: None, lambda *_: None, nice=nice)
        s.submit(1)
        assert s.flush(5)
        s.close()
        assert seen[-1] == want, (nice, seen)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base


@pytest.mark.ros
@pytest.mark.timeout(180)
def test_fusion_node_that_cannot_save_says_so_and_exits_1(sim_bag, tmp_path):
    from helpers.ros import fed_fusion_node

    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the map's parent directory should be")
    with fed_fusion_node(sim_bag, tmp_path, blocker / "map", "autosave_period:=1.0") as (io, p, frames):
        for fr in frames[:10]:
            io.frame(fr, fr.stamp, wait=0.3)
        assert io.poses, "fusion_node posed nothing"

        # the first autosave comes <= 1 s after the first fused frame, /diagnostics at 1 Hz
        error_seen = io.ros.spin_until(lambda: io.status("map not saved", min_level=2) is not None, 6.0, p)
        assert error_seen, [st.message for m in io.diags[-3:] for st in m.status]
        n = len(io.poses)
        for fr in frames[7:10]:  # the node goes on (new stamps are processed)
            io.frame(fr, fr.stamp + 10.0, wait=0.3)
        assert p.poll() is None
        p.send_signal(signal.SIGINT)
        rc = p.wait(60)
    assert rc == 1, rc  # the final save failed: not a clean exit
    log = (tmp_path / "fusion.log").read_text()
    assert "map not saved" in log and "error while closing" in log, log[-2000:]
    assert n > 0


# fusion_node with a write that takes 3 s (the test's own patch of the node, started as the node's process)
SLOW_WRITE = (
    "import sys, time\n"
    "import lapnav_ros.nodes.fusion_node as m\n"
    "write = m.FusionNode.write\n"
    "m.FusionNode.write = lambda self, *a, **k: (time.sleep(3.0), write(self, *a, **k))[1]\n"
    "sys.exit(m.main())\n"
)


@pytest.mark.ros
@pytest.mark.timeout(180)
def test_save_map_service_does_not_hold_up_the_poses(sim_bag, tmp_path):
    """/lapnav/save_map answers when the map is on disk, but while it is written (3 s here) the node goes on
    posing the frames that come in: the write is off the executor."""
    from std_srvs.srv import Trigger

    from helpers.ros import fed_fusion_node

    run = [sys.executable, "-c", SLOW_WRITE]
    with fed_fusion_node(sim_bag, tmp_path, tmp_path / "map", "autosave_period:=0.0", run=run) as (io, p, frames):
        for fr in frames[:6]:
            io.frame(fr, fr.stamp, wait=0.3)
        assert io.poses, "fusion_node posed nothing"
        client = io.ros.node.create_client(Trigger, "/lapnav/save_map")
        assert io.ros.spin_until(client.service_is_ready, 20, p)
        fut = client.call_async(Trigger.Request())
        n = len(io.poses)
        for fr in frames[6:12]:  # 6 x 0.3 s: the write is still running
            io.frame(fr, fr.stamp, wait=0.3)
        posed_during, answered_early = len(io.poses) - n, fut.done()
        assert io.ros.spin_until(fut.done, 30, p), "no answer from /lapnav/save_map"
        assert fut.result().success, fut.result().message
        assert (tmp_path / "map" / "manifest.json").is_file()
    assert not answered_early  # the answer waits for the write ...
    assert posed_during >= 3, posed_during  # ... the poses do not
