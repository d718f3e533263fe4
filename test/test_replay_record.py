"""lapnav replay / record: the timing core (fake clock), the bag source, QoS choice, the stamp synchronizer,
in-process publish -> record over rclpy, and the command-line error paths (exit 2, one line)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

import msg_adapters as ma
from lapnav.camera import StereoCamera
from lapnav.errors import InputError
from lapnav.frames import StereoFrame
from lapnav.geometry import make_T
from lapnav_ros import bags
from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS, adapted_subscription_qos, is_sensor_type, qos_for_type
from lapnav_ros.replay import BagSource, ReplayOptions, play, schedule
from lapnav_ros.sequence import write_sequence_bag
from lapnav_ros.sync import StampSynchronizer

pytestmark = pytest.mark.ros

NS = 1_000_000_000
CAM = StereoCamera.rectified(32, 24, 30.0, 30.0, 15.5, 11.5, 0.004)


def tiny_frames(n=6, t0=50.0, period=0.1, seed=0):
    rng = np.random.default_rng(seed)
    return [
        StereoFrame(
            t0 + i * period,
            rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
            rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
            make_T(t=[0, 0, 0.001 * i]),
        )
        for i in range(n)
    ]


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "tiny"
    write_sequence_bag(path, CAM, tiny_frames())
    return path


class FakeClock:
    def __init__(self):
        self.t = 100.0
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, dt):
        assert dt > 0
        self.sleeps.append(dt)
        self.t += dt


# ------------------------------------------------------------------------------------------------ timing core
def test_schedule_rate_offset_loop():
    items = [(10 * NS + k * NS // 4, k) for k in range(5)]  # 10.00 .. 11.00 s
    got = list(schedule(lambda: items, 10 * NS, 5 * NS // 4, rate=1.0))
    assert [d for d, _p, _i in got] == pytest.approx([0, 0.25, 0.5, 0.75, 1.0])
    got = list(schedule(lambda: items, 10 * NS, 5 * NS // 4, rate=2.0))
    assert [d for d, _p, _i in got] == pytest.approx([0, 0.125, 0.25, 0.375, 0.5])
    got = list(schedule(lambda: items, 10 * NS, 5 * NS // 4, rate=0.5, start_offset=0.5))
    assert [i for _d, _p, i in got] == [2, 3, 4]
    assert [d for d, _p, _i in got] == pytest.approx([0, 0.5, 1.0])
    got = list(schedule(lambda: items, 10 * NS, 5 * NS // 4, loop=True, max_passes=3))
    assert [i for _d, _p, i in got] == [0, 1, 2, 3, 4] * 3
    assert [p for _d, p, _i in got] == [0] * 5 + [1] * 5 + [2] * 5
    dues = [d for d, _p, _i in got]
    assert dues[5] == pytest.approx(1.25) and dues[10] == pytest.approx(2.5)  # one period after each pass
    assert np.all(np.diff(dues) > 0)
    # a loop over nothing (offset past the end) terminates
    assert list(schedule(lambda: items, 10 * NS, NS, loop=True, start_offset=5.0)) == []


def test_play_follows_due_times_and_stops():
    clock = FakeClock()
    sent = []
    items = [(0.0, 0, "a"), (0.25, 0, "b"), (0.25, 0, "c"), (1.0, 0, "d")]
    n = play(items, lambda x: sent.append((x, clock.t - 100.0)), clock=clock, sleep=clock.sleep, max_sleep=0.1)
    assert n == 4
    assert [x for x, _t in sent] == ["a", "b", "c", "d"]
    assert [t for _x, t in sent] == pytest.approx([0.0, 0.25, 0.25, 1.0])
    assert max(clock.sleeps) <= 0.1 + 1e-12  # sliced so that stop requests are seen
    clock2 = FakeClock()
    got = []
    n = play(items, got.append, should_stop=lambda: clock2.t - 100.0 > 0.5, clock=clock2, sleep=clock2.sleep)
    assert n == 3 and got == ["a", "b", "c"] and clock2.t - 100.0 < 0.7


def test_play_catches_up_without_sleeping():
    clock = FakeClock()
    sent = []

    def slow_publish(x):  # each publish takes 0.3 s: behind schedule, no sleeping until caught up
        sent.append(clock.t - 100.0)
        clock.t += 0.3

    play([(0.1 * k, 0, k) for k in range(5)], slow_publish, clock=clock, sleep=clock.sleep)
    assert sent == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.2])
    assert clock.sleeps == []


def test_bag_source(tiny_bag):
    src = BagSource(tiny_bag)
    assert set(src.topics) == {bags.LEFT_IMAGE, bags.RIGHT_IMAGE, bags.LEFT_INFO, bags.RIGHT_INFO, bags.GT_POSE}
    assert src.message_count == 30 and src.start_ns == 50 * NS
    assert src.duration_ns == pytest.approx(0.5 * NS, abs=2)
    assert src.pass_period_ns == pytest.approx(0.6 * NS, abs=5)  # + one frame period
    items = list(src.read_pass())
    assert len(items) == 30 and all(isinstance(d, bytes) for _t, (_tp, d) in items)
    assert [t for t, _ in items] == sorted(t for t, _ in items)
    assert items == [(t, (tp, d)) for tp, t, (_m, d) in bags.read_messages(tiny_bag, raw=True)]
    later = list(src.read_pass(start_ns=50 * NS + 300_000_000))
    assert len(later) == 15
    only = BagSource(tiny_bag, [bags.LEFT_IMAGE])
    assert list(only.topics) == [bags.LEFT_IMAGE] and only.message_count == 6
    with pytest.raises(InputError, match="not in the bag: /nope"):
        BagSource(tiny_bag, ["/nope"])


def test_replay_options_validate():
    ReplayOptions().validate()
    for bad in (dict(rate=0), dict(rate=-1), dict(rate=float("nan")), dict(start_offset=-0.1), dict(linger=-1)):
        with pytest.raises(InputError):
            ReplayOptions(**bad).validate()


# ------------------------------------------------------------------------------------------------------- QoS
def test_qos_profiles():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    assert SENSOR_QOS.reliability == ReliabilityPolicy.BEST_EFFORT
    assert SENSOR_QOS.history == HistoryPolicy.KEEP_LAST and 1 <= SENSOR_QOS.depth <= 10
    assert RELIABLE_QOS.reliability == ReliabilityPolicy.RELIABLE and RELIABLE_QOS.history == HistoryPolicy.KEEP_LAST
    assert qos_for_type("sensor_msgs/msg/Image") is SENSOR_QOS and qos_for_type("sensor_msgs/Image") is SENSOR_QOS
    for t in (
        "sensor_msgs/msg/CameraInfo",
        "geometry_msgs/msg/PoseStamped",
        "sensor_msgs/msg/PointCloud2",
        "stereo_msgs/msg/DisparityImage",
        "nav_msgs/msg/Path",
    ):
        assert qos_for_type(t) is RELIABLE_QOS and not is_sensor_type(t)

    def info(rel, dur=DurabilityPolicy.VOLATILE):
        return SimpleNamespace(qos_profile=SimpleNamespace(reliability=rel, durability=dur))

    R, B = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT
    assert adapted_subscription_qos([info(R), info(R)]).reliability == R
    assert adapted_subscription_qos([info(R), info(B)]).reliability == B
    assert adapted_subscription_qos([]).reliability == B
    latched = adapted_subscription_qos([info(R, DurabilityPolicy.TRANSIENT_LOCAL)], depth=7)
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 7
    assert (
        adapted_subscription_qos([info(R, DurabilityPolicy.TRANSIENT_LOCAL), info(R)]).durability
        == DurabilityPolicy.VOLATILE
    )


# ---------------------------------------------------------------------------------------------- synchronizer
def stamped(t, tag=None):
    s = ma.sec_to_stamp(t)
    return SimpleNamespace(header=SimpleNamespace(stamp=s), tag=tag if tag is not None else t)


def test_sync_exact():
    out = []
    sync = StampSynchronizer(2, 0.0, 5, lambda a, b: out.append((a.tag, b.tag)))
    sync.add(0, stamped(1.0, "L1"))
    sync.add(0, stamped(1.1, "L2"))
    sync.add(1, stamped(1.1, "R2"))  # completes 1.1: L1 (never matched) is dropped
    sync.add(1, stamped(1.0, "R1"))  # older than the delivered set: no partner left, waits
    sync.add(1, stamped(1.2, "R3"))
    sync.add(0, stamped(1.2, "L3"))
    sync.add(0, stamped(1.3000001, "L4"))
    sync.add(1, stamped(1.3, "R4"))  # 0.1 us apart: not equal, slop 0
    assert out == [("L2", "R2"), ("L3", "R3")]
    assert sync.delivered == 2 and sync.dropped == 2  # L1 and R1
    assert sync.pending() == [1, 1]


def test_sync_approximate_three_inputs():
    out = []
    sync = StampSynchronizer(3, slop=0.01, queue=4, callback=lambda *m: out.append(tuple(x.tag for x in m)))
    for k in range(5):
        t = 2.0 + k * 0.05
        sync.add(2, stamped(t + 0.004, f"c{k}"))
        sync.add(0, stamped(t, f"a{k}"))
        if k != 2:
            sync.add(1, stamped(t - 0.003, f"b{k}"))
    assert out == [("a0", "b0", "c0"), ("a1", "b1", "c1"), ("a3", "b3", "c3"), ("a4", "b4", "c4")]
    assert sync.pending() == [0, 0, 0]
    # the closest candidate is chosen, and a set wider than the slop is not
    out.clear()
    sync.add(0, stamped(9.000, "x"))
    sync.add(1, stamped(8.995, "far"))
    sync.add(1, stamped(9.001, "near"))
    sync.add(2, stamped(9.0125, "late"))  # spread 9.000 .. 9.0125 > 10 ms: nothing
    assert out == []
    sync.add(2, stamped(9.004, "ok"))
    assert out == [("x", "near", "ok")]


def test_sync_bounded_queues_and_errors():
    sync = StampSynchronizer(2, 0.0, queue=3, callback=None)
    for k in range(100):
        sync.add(0, stamped(float(k)))  # input 1 stalled: memory stays bounded
    assert sync.pending() == [3, 0] and sync.dropped == 97
    sync.add(1, stamped(98.0))
    assert sync.delivered == 1 and sync.pending() == [1, 0]
    sync.clear()
    assert sync.pending() == [0, 0]
    with pytest.raises(IndexError):
        sync.add(2, stamped(0.0))
    for bad in (dict(n_inputs=0), dict(n_inputs=2, queue=0), dict(n_inputs=2, slop=-1.0)):
        with pytest.raises(ValueError):
            StampSynchronizer(**bad)


def test_sync_threads():
    """Concurrent adds (a multi-threaded executor) deliver each pair exactly once."""
    out = []
    sync = StampSynchronizer(2, 0.0, 200, lambda a, b: out.append((a.tag, b.tag)))
    msgs = [[stamped(k * 0.01, (i, k)) for k in range(150)] for i in range(2)]
    ths = [threading.Thread(target=lambda i=i: [sync.add(i, m) for m in msgs[i]]) for i in range(2)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    assert sorted(out) == [((0, k), (1, k)) for k in range(150)]


# --------------------------------------------------------------------------------------- rclpy, in-process
def same_payload(sent: bytes, received: bytes) -> bool:
    """Equal bytes, except that a DDS transport may zero-pad a payload to a multiple of 4 bytes (between
    processes it does; within one participant it does not)."""
    extra = received[len(sent) :]
    return received[: len(sent)] == sent and len(extra) in (0, -len(sent) % 4) and not any(extra)


def spin_until_subscribed(rec, node, ctx, timeout: float = 20.0):
    """An executor spinning ``node`` until the recorder ``rec`` has subscribed to all its topics (or the time is
    up); returns it and the test's deadline (now + timeout)."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    t_end = time.monotonic() + timeout
    while rec.waiting_for and time.monotonic() < t_end:
        rec.poll()
        ex.spin_once(timeout_sec=0.05)
    return ex, t_end


def test_player_and_recorder_in_process(tiny_bag, tmp_path):
    """BagPlayer publishes the bag's bytes with the contract QoS; Recorder (same process, another node)
    records them back into a bag with identical message bodies."""
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import ReliabilityPolicy

    from lapnav_ros.record import Recorder
    from lapnav_ros.replay import BagPlayer

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        pub_node = rclpy.create_node("test_player", context=ctx)
        rec_node = rclpy.create_node("test_recorder", context=ctx)
        player = BagPlayer(pub_node, BagSource(tiny_bag), ReplayOptions(rate=4.0, linger=0.3))
        assert sorted(player.wait_topics) == [bags.LEFT_IMAGE, bags.RIGHT_IMAGE]
        out = tmp_path / "rec"
        writer = bags.BagWriter(out).__enter__()
        topics = [bags.LEFT_IMAGE, bags.RIGHT_IMAGE, bags.LEFT_INFO, "stereo/right/camera_info", bags.GT_POSE]
        rec = Recorder(rec_node, writer, topics, {bags.GT_POSE: "geometry_msgs/msg/PoseStamped"})
        ex, t_end = spin_until_subscribed(rec, rec_node, ctx)
        assert rec.waiting_for == []
        assert rec.topics[3] == bags.RIGHT_INFO  # relative names resolved
        # publishers: images best effort, the rest reliable; the recorder adapted to them
        for topic in topics:
            (info,) = [i for i in rec_node.get_publishers_info_by_topic(topic) if i.node_name == "test_player"]
            want = ReliabilityPolicy.BEST_EFFORT if "image" in topic else ReliabilityPolicy.RELIABLE
            assert info.qos_profile.reliability == want, topic
        assert player.wait_for_subscribers(1, timeout=20, settle=0.2)
        th = threading.Thread(target=player.run)
        th.start()
        while th.is_alive() or time.monotonic() < t_end and rec.total < 30:
            ex.spin_once(timeout_sec=0.05)
            if rec.total >= 30:
                break
        th.join(timeout=20)
        for _ in range(20):
            ex.spin_once(timeout_sec=0.02)
        rec.close()
        assert player.published == 30
        assert rec.counts == {t: 6 for t in rec.topics}
        want = {}
        for topic, _t, (msgtype, data) in bags.read_messages(tiny_bag, raw=True):
            want.setdefault(topic, []).append((msgtype, data))
        got = {}
        for topic, _t, (msgtype, data) in bags.read_messages(out, raw=True):
            got.setdefault(topic, []).append((msgtype, data))
        assert set(got) == set(rec.topics)
        for t in rec.topics:  # the same bytes, in order
            assert len(got[t]) == len(want[t])
            for (mt_g, recv), (mt_w, sent) in zip(got[t], want[t]):
                assert mt_g == mt_w and same_payload(sent, recv), t
        ex.shutdown()
    finally:
        ctx.try_shutdown()


def test_recorder_max_messages_and_bad_type(tmp_path):
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import String

    from lapnav_ros.qos import RELIABLE_QOS
    from lapnav_ros.record import Recorder, parse_type_overrides

    assert parse_type_overrides(["/a:std_msgs/msg/String", "b/c:sensor_msgs/msg/Image"]) == {
        "/a": "std_msgs/msg/String",
        "b/c": "sensor_msgs/msg/Image",
    }
    for bad in ("/a", "/a:String", "/a:nope_msgs/msg/Nope"):
        with pytest.raises(InputError, match="--type"):
            parse_type_overrides([bad])
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("test_rec_max", context=ctx)
        pub = node.create_publisher(String, "/lapnav_test/chatter", RELIABLE_QOS)
        writer = bags.BagWriter(tmp_path / "m").__enter__()
        rec = Recorder(node, writer, ["/lapnav_test/chatter"], max_messages=5)
        ex, t_end = spin_until_subscribed(rec, node, ctx)
        while pub.get_subscription_count() < 1 and time.monotonic() < t_end:
            time.sleep(0.02)
        for k in range(9):
            pub.publish(String(data=f"m{k}"))
        while not rec.done and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        for _ in range(10):
            ex.spin_once(timeout_sec=0.02)
        rec.close()
        rec.close()  # idempotent
        msgs = [m.data for _t, _n, m in bags.read_messages(tmp_path / "m")]
        assert msgs == [f"m{k}" for k in range(5)] and rec.total == 5
        with pytest.raises(InputError, match="no topics"):
            Recorder(node, None, [])
        ex.shutdown()
    finally:
        ctx.try_shutdown()


# ------------------------------------------------------------------------------------------- command line
def test_cli_errors(tmp_path, tiny_bag, capsys):
    from lapnav_ros.cli.main import main

    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    cases = [
        (["replay", str(tmp_path / "missing")], "no such bag"),
        (["replay", str(tmp_path / "junk.mcap")], "not a readable rosbag2 bag"),
        (["replay", str(tiny_bag), "--topics", "/nope"], "not in the bag"),
        (["replay", str(tiny_bag), "--rate", "0"], "rate must be a positive"),
        (["replay", str(tiny_bag), "--start-offset", "-1"], "start offset"),
        (["replay", str(tiny_bag), "--wait-subscribers", "-2"], "--wait-subscribers"),
        (["record", "-o", str(tiny_bag), "/x"], "exists"),
        (["record", "-o", str(tmp_path / "o"), "/x", "--type", "/x:nope/msg/Nope"], "not available"),
        (["record", "-o", str(tmp_path / "o"), "/x", "--duration", "0"], "--duration"),
        (["record", "-o", str(tmp_path / "o"), "/x", "--max-messages", "0"], "--max-messages"),
    ]
    for argv, text in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and text in err[0] and err[0].startswith(f"lapnav {argv[0]}: error:"), (argv, err)
    assert not (tmp_path / "o").exists()


def test_looped_player_and_signal_stop(tiny_bag, tmp_path):
    """--loop keeps publishing pass after pass at the bag's rate; SIGTERM / SIGINT inside a RosSession only
    request a stop (the recorder closes its bag, which stays readable) and the old handlers come back."""
    import os
    import signal

    from lapnav_ros.record import RosSession, record
    from lapnav_ros.replay import BagPlayer

    old_term = signal.getsignal(signal.SIGTERM)
    with RosSession("test_loop") as ros:
        player = BagPlayer(
            ros.node,
            BagSource(tiny_bag, [bags.LEFT_IMAGE, bags.GT_POSE]),
            ReplayOptions(loop=True, rate=10.0, linger=0.0),
        )
        t0 = time.monotonic()
        n = player.run(should_stop=lambda: player.published >= 40)
        dt = time.monotonic() - t0
        assert n == 40 and player.pass_index == 3  # 12 messages per pass
        # 40 messages = 3 passes of 0.6 s + 3 frames of 0.1 s, at rate 10: about 0.19 s of bag timing
        assert 0.15 < dt < 5.0
        assert not ros.stop_requested
        writer = bags.BagWriter(tmp_path / "sig").__enter__()
        timer = threading.Timer(0.5, lambda: os.kill(os.getpid(), signal.SIGTERM))
        timer.start()
        rec = record(ros, writer, ["/lapnav_test/never_published"], duration=20)
        timer.join()
        assert ros.stop_requested and ros.signum == signal.SIGTERM and rec.total == 0
    assert signal.getsignal(signal.SIGTERM) is old_term
    assert bags.bag_topics(tmp_path / "sig") == {}  # closed: a valid, empty bag
    with RosSession("test_sigint") as ros:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert ros.stop_requested and ros.signum == signal.SIGINT


def test_a_looped_pass_moves_its_stamps_on(tiny_bag):
    """--loop: each later pass's header stamps follow the previous pass's (by the pass period), so a graph does not
    drop them as stale (issue 33); the first pass goes out as recorded."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import Image

    import msg_adapters as ma
    from lapnav_ros.qos import RELIABLE_QOS, SENSOR_QOS
    from lapnav_ros.record import RosSession
    from lapnav_ros.replay import BagPlayer

    got = {"img": [], "pose": []}
    with RosSession("test_loop_stamps") as ros:
        ros.node.create_subscription(Image, bags.LEFT_IMAGE, lambda m: got["img"].append(m.header.stamp), SENSOR_QOS)
        ros.node.create_subscription(
            PoseStamped, bags.GT_POSE, lambda m: got["pose"].append(m.header.stamp), RELIABLE_QOS
        )
        src = BagSource(tiny_bag, [bags.LEFT_IMAGE, bags.GT_POSE])
        player = BagPlayer(ros.node, src, ReplayOptions(loop=True, rate=2.0, linger=0.0))
        assert player.wait_for_subscribers(1, timeout=20)
        stop = threading.Event()
        spin = threading.Thread(target=lambda: [ros.spin_once(0.02) for _ in iter(stop.is_set, True)], daemon=True)
        spin.start()
        player.run(should_stop=lambda: player.published >= 36)  # 3 passes of 12
        time.sleep(0.5)
        stop.set()
        spin.join(2)
    for k in ("img", "pose"):
        t = [ma.stamp_to_sec(s) for s in got[k]]
        assert len(t) >= 12, (k, len(t))
        assert all(b > a for a, b in zip(t, t[1:])), (k, t)  # strictly increasing across the seams
        period = src.pass_period_ns / 1e9
        assert t[-1] - t[0] > 1.5 * period  # they did move on by the pass period


def test_wait_for_graph_needs_every_internal_edge(tiny_bag):
    """--wait-graph: an internal topic without a publisher or a subscriber keeps the player waiting (and a
    timeout says which); once another node publishes and subscribes it, and the replayed topics' readers are
    matched, the wait ends."""
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import CameraInfo, Image

    from lapnav_ros.replay import BagPlayer

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        pub_node = rclpy.create_node("test_player_g", context=ctx)
        other = rclpy.create_node("test_graph_g", context=ctx)
        player = BagPlayer(pub_node, BagSource(tiny_bag), ReplayOptions(rate=4.0))
        internal = ["/test_graph/depth"]
        t0 = time.monotonic()
        assert not player.wait_for_graph(internal, timeout=0.5, settle=0.0)
        assert time.monotonic() - t0 >= 0.5
        assert player.graph_waiting_on(internal) == internal
        other.create_publisher(Image, "/test_graph/depth", SENSOR_QOS)
        other.create_subscription(Image, "/test_graph/depth", lambda m: None, SENSOR_QOS)
        other.create_subscription(CameraInfo, bags.LEFT_INFO, lambda m: None, RELIABLE_QOS)
        assert player.wait_for_graph(internal, timeout=20, settle=0.0), player.graph_waiting_on(internal)
        assert player.publishers[bags.LEFT_INFO].get_subscription_count() >= 1
    finally:
        ctx.try_shutdown()
