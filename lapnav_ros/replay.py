"""Replay of a rosbag2 bag onto live topics with the bag's timing (what ``lapnav replay`` runs).

Timing: a message logged at bag time ``t`` is published ``(t - bag_start - start_offset) / rate`` seconds
after playback begins; messages before ``start_offset`` are skipped. With ``loop`` the bag is played again
and again, each pass starting one mean message period (of the busiest topic) after the previous pass ended,
so a looped sequence keeps its frame rate across the seam, and its header stamps move on by the same amount
(msg_adapters.stamps.shift_serialized_stamp): stamps keep increasing, so the graph does not drop a later pass as
stale (a time jump back).

Publishing sends the bag's serialized CDR bytes as they are (``Publisher.publish(bytes)``: no deserialise /
serialise per message). Image topics get sensor-data QoS, all others reliable (lapnav_ros.qos).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

from lapnav.errors import InputError
from msg_adapters.stamps import HEADER_FIRST_TYPES, shift_serialized_stamp

from . import bags
from .qos import is_sensor_type, qos_for_type

T = TypeVar("T")

NS = 1_000_000_000


@dataclass
class ReplayOptions:
    rate: float = 1.0  # playback speed factor (2.0 = twice as fast as recorded); > 0
    start_offset: float = 0.0  # seconds of the bag skipped at its start; >= 0
    loop: bool = False  # play the bag again and again until stopped
    topics: list[str] | None = None  # topics to play; None = all
    linger: float = 0.5  # seconds to wait after the last message for delivery to finish

    def validate(self) -> None:
        if not (self.rate > 0 and self.rate < float("inf")):
            raise InputError(f"replay rate must be a positive number, got {self.rate}")
        if not self.start_offset >= 0:
            raise InputError(f"replay start offset must be >= 0 s, got {self.start_offset}")
        if not self.linger >= 0:
            raise InputError(f"replay linger must be >= 0 s, got {self.linger}")


# ----------------------------------------------------------------------------------------------- timing core
def schedule(
    read_pass: Callable[[], Iterable[tuple[int, T]]],
    bag_start_ns: int,
    pass_period_ns: int,
    rate: float = 1.0,
    start_offset: float = 0.0,
    loop: bool = False,
    max_passes: int | None = None,
) -> Iterator[tuple[float, int, T]]:
    """(due seconds after playback start, pass index, item) for every item of ``read_pass()`` — an iterable of
    (log time ns, item) in time order, read afresh for each pass. Items before ``bag_start + start_offset``
    are skipped. Pass k is shifted by k * ``pass_period_ns`` of bag time."""
    origin = bag_start_ns + int(round(start_offset * NS))
    passes = 0
    while True:
        shift = passes * pass_period_ns
        n = 0
        for t_ns, item in read_pass():
            if t_ns < origin:
                continue
            n += 1
            yield (t_ns - origin + shift) / NS / rate, passes, item
        passes += 1
        if not loop or n == 0 or (max_passes is not None and passes >= max_passes):
            return


def play(
    items: Iterable[tuple[float, int, T]],
    publish: Callable[[T], None],
    should_stop: Callable[[], bool] = lambda: False,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    max_sleep: float = 0.1,
) -> int:
    """Publish each item at its due time (seconds after the call); returns the number published. Sleeps in
    slices of at most ``max_sleep`` so that ``should_stop`` is checked while waiting. A publisher that falls
    behind does not sleep (messages go out as fast as possible until it catches up)."""
    t0 = clock()
    n = 0
    for due, _pass, item in items:
        while True:
            if should_stop():
                return n
            wait = t0 + due - clock()
            if wait <= 0:
                break
            sleep(min(wait, max_sleep))
        publish(item)
        n += 1
    return n


# ----------------------------------------------------------------------------------------------- bag source
@dataclass
class BagTopic:
    topic: str
    msgtype: str
    count: int


class BagSource:
    """The selected topics of a bag, read as (log time ns, (topic, serialized bytes)) pass after pass."""

    def __init__(self, path: str | os.PathLike, topics: Iterable[str] | None = None):
        self.path = path
        r = bags.open_reader(path)
        try:
            conns = list(r.connections)
            self.start_ns = int(r.start_time) if r.message_count else 0
            self.duration_ns = int(r.duration) if r.message_count else 0
        finally:
            r.close()
        present = {}
        for c in conns:
            t = present.setdefault(c.topic, BagTopic(c.topic, c.msgtype, 0))
            t.count += int(c.msgcount)
        if topics is not None:
            wanted = list(dict.fromkeys(topics))
            absent = [t for t in wanted if t not in present]
            if absent:
                raise InputError(
                    f"{path}: topic(s) not in the bag: {', '.join(absent)} "
                    f"(bag has: {', '.join(sorted(present)) or 'none'})"
                )
            present = {t: present[t] for t in wanted}
        if not present:
            raise InputError(f"{path}: the bag has no topics")
        self.topics: dict[str, BagTopic] = present

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def pass_period_ns(self) -> int:
        """Bag duration plus one mean period of the busiest topic (the gap between looped passes)."""
        busiest = max(t.count for t in self.topics.values())
        gap = self.duration_ns // (busiest - 1) if busiest > 1 else 0
        return self.duration_ns + gap

    def read_pass(self, start_ns: int | None = None) -> Iterator[tuple[int, tuple[str, bytes]]]:
        """A damaged bag (a chunk whose CRC does not match) raises InputError naming the file and the chunk."""
        r = bags.open_reader(self.path)
        try:
            conns = [c for c in r.connections if c.topic in self.topics]
            msgs = r.messages(connections=conns, start=start_ns)
            while True:
                try:
                    conn, t, data = next(msgs)
                except StopIteration:
                    return
                except Exception as e:  # noqa: BLE001 - rosbags raises several types on a damaged chunk
                    raise bags.corrupt_bag_error(self.path, e) from None
                yield int(t), (conn.topic, bytes(data))
        finally:
            r.close()


# ----------------------------------------------------------------------------------------------- ROS player
# the topics lapnav's nodes publish to each other: the graph is connected when each has a publisher and a subscriber
GRAPH_TOPICS = ("/stereo/left/image_rect", "/stereo/right/image_rect", "/stereo/depth")


def graph_waiting_on(node, publishers: dict, internal: Iterable[str] = GRAPH_TOPICS) -> list[str]:
    """What keeps the graph downstream of ``node`` from being connected end to end, as seen from its graph cache:
    an ``internal`` topic (one the graph's nodes publish to each other) without both a publisher and a
    subscriber, or one of ``publishers`` (topic -> this node's publisher) with a discovered subscriber its writer
    has not matched yet (a node whose camera_info reader is still unmatched drops the first frames). Empty when
    connected."""
    waiting = [t for t in internal if node.count_publishers(t) < 1 or node.count_subscribers(t) < 1]
    for t, pub in publishers.items():
        if pub.get_subscription_count() < node.count_subscribers(t):
            waiting.append(t)
    return waiting


def _wait_until(ready: Callable[[], bool], timeout: float | None, should_stop: Callable[[], bool], settle) -> bool:
    """Poll ``ready`` every 50 ms until it holds (then sleep ``settle`` s: True), ``should_stop`` says so or
    ``timeout`` s passed (False; None = no limit)."""
    t_end = None if not timeout else time.monotonic() + timeout
    while True:
        if ready():
            time.sleep(settle)
            return True
        if should_stop() or (t_end is not None and time.monotonic() > t_end):
            return False
        time.sleep(0.05)


class BagPlayer:
    """Publishers for a BagSource on one rclpy node, and the playback loop."""

    def __init__(self, node, source: BagSource, options: ReplayOptions):
        options.validate()
        self.node = node
        self.source = source
        self.options = options
        self.published = 0
        self._bag_time, self._pass = options.start_offset, 0  # where ``run`` is in the bag (set as it plays)
        self.publishers = {}
        for bt in source.topics.values():
            try:
                cls = bags.rclpy_class(bt.msgtype)
            except (ImportError, AttributeError, ValueError):
                node.get_logger().warning(f"{bt.topic}: no Python message class for {bt.msgtype}: not replayed")
                continue
            self.publishers[bt.topic] = node.create_publisher(cls, bt.topic, qos_for_type(bt.msgtype))
        if not self.publishers:
            raise InputError(f"{source.path}: none of the bag's message types can be published here")

    @property
    def image_topics(self) -> list[str]:
        return [t for t in self.publishers if is_sensor_type(self.source.topics[t].msgtype)]

    @property
    def wait_topics(self) -> list[str]:
        """The topics whose subscribers ``wait_for_subscribers`` counts: the stereo camera images of the bag
        (CONTRACT §1), else its image topics, else all its topics (ground-truth images are not waited for:
        the pipeline does not subscribe to them)."""
        camera = [t for t in (bags.LEFT_IMAGE, bags.RIGHT_IMAGE) if t in self.publishers]
        return camera or self.image_topics or list(self.publishers)

    def wait_for_subscribers(
        self,
        n: int,
        timeout: float | None = None,
        should_stop: Callable[[], bool] = lambda: False,
        topics: Iterable[str] | None = None,
        settle: float = 0.3,
    ) -> bool:
        """Wait until each of ``topics`` (default ``wait_topics``) has at least ``n`` matched subscriptions
        (counted by the DDS writer), then ``settle`` seconds more so that the readers have matched the
        writers too (a best-effort reader drops data of a writer it has not matched yet); False on timeout
        or stop."""
        topics = list(topics) if topics is not None else self.wait_topics
        unknown = [t for t in topics if t not in self.publishers]
        if unknown:
            raise InputError(f"cannot wait on topics that are not replayed: {', '.join(unknown)}")
        ready = lambda: all(self.publishers[t].get_subscription_count() >= n for t in topics)  # noqa: E731
        return _wait_until(ready, timeout, should_stop, settle)

    def graph_waiting_on(self, internal: Iterable[str]) -> list[str]:
        """``graph_waiting_on`` for this player's publishers."""
        return graph_waiting_on(self.node, self.publishers, internal)

    def wait_for_graph(
        self,
        internal: Iterable[str],
        timeout: float | None = None,
        should_stop: Callable[[], bool] = lambda: False,
        settle: float = 1.0,
    ) -> bool:
        """Wait until ``graph_waiting_on(internal)`` is empty, then ``settle`` seconds more (endpoints this node
        has discovered may not have matched each other yet); False on timeout or stop."""
        internal = list(internal)
        return _wait_until(lambda: not self.graph_waiting_on(internal), timeout, should_stop, settle)

    @property
    def pass_index(self) -> int:
        """The loop pass (0: the first) of the message ``run`` played last; 0 before it ran."""
        return self._pass

    def matched(self) -> dict[str, int]:
        return {t: p.get_subscription_count() for t, p in self.publishers.items()}

    def run(
        self,
        should_stop: Callable[[], bool] = lambda: False,
        progress: Callable[[int, float, int], None] | None = None,
        progress_every: float = 1.0,
    ) -> int:
        """Play; ``progress(published, bag seconds, pass)`` is called about every ``progress_every`` s.
        Returns the number of messages published."""
        o = self.options
        src = self.source
        start_ns = src.start_ns + int(round(o.start_offset * NS))
        items = schedule(
            lambda: src.read_pass(start_ns), src.start_ns, src.pass_period_ns, o.rate, o.start_offset, o.loop
        )
        last = [time.monotonic()]

        stamped = {t for t, bt in src.topics.items() if bt.msgtype in HEADER_FIRST_TYPES}

        def publish(item):
            topic, data = item
            pub = self.publishers.get(topic)
            if pub is None:
                return
            if self._pass and topic in stamped:  # a later pass of a loop: its stamps after the previous pass's
                data = shift_serialized_stamp(data, self._pass * src.pass_period_ns)
            pub.publish(data)
            self.published += 1
            now = time.monotonic()
            if progress is not None and now - last[0] >= progress_every:
                last[0] = now
                progress(self.published, self._bag_time, self._pass)

        def tracked():
            for due, k, item in items:
                self._bag_time, self._pass = due * o.rate + o.start_offset - k * src.pass_period_ns / NS, k
                yield due, k, item

        self._bag_time, self._pass = o.start_offset, 0
        play(tracked(), publish, should_stop)
        self.finish()
        return self.published

    def finish(self) -> None:
        """Let the last messages reach their readers: reliable ones until acknowledged (bounded)."""
        from rclpy.duration import Duration

        t_end = time.monotonic() + self.options.linger
        for pub in self.publishers.values():
            left = max(0.0, t_end - time.monotonic())
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * NS)))
        time.sleep(max(0.0, t_end - time.monotonic()))
