"""Recording live topics into an MCAP bag (what ``lapnav record`` runs), and the signal-aware rclpy session
that ``lapnav record`` and ``lapnav replay`` share.

A topic's type comes from ``--type`` or from the ROS graph. A topic is subscribed once it has a publisher, with
a QoS that matches every publisher present then (best effort if any is best effort; lapnav_ros.qos), as raw
serialized bytes (``raw=True``), which go into the bag unchanged through lapnav_ros.bags.BagWriter. The log time
of a message is its receive time (node clock).
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterable

from lapnav.errors import InputError

from . import bags
from .qos import adapted_subscription_qos


class RosSession:
    """rclpy context + one node, with SIGINT/SIGTERM turned into a stop request (``stop_requested``)
    instead of rclpy's own shutdown, so that the caller can close its files before exiting."""

    def __init__(self, node_name: str, signals=(signal.SIGINT, signal.SIGTERM)):
        self.node_name = node_name
        self.signals = signals
        self._stop = threading.Event()
        self._old = {}
        self.context = None
        self.node = None
        self.executor = None
        self.signum = None

    def __enter__(self) -> RosSession:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._old[s] = signal.signal(s, self._on_signal)
        self.context = Context()
        from .node_base import ensure_local_ros_env

        ensure_local_ros_env()  # LOCALHOST unless the user chose a range (its profile); frame buffers reused
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(self.node_name, context=self.context)
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        return self

    def _on_signal(self, signum, _frame):
        self.signum = signum
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def spin_once(self, timeout: float = 0.1) -> None:
        self.executor.spin_once(timeout_sec=timeout)

    def __exit__(self, *exc):
        try:
            if self.executor is not None:
                self.executor.shutdown()
            if self.node is not None:
                self.node.destroy_node()
            if self.context is not None and self.context.ok():
                self.context.shutdown()
        finally:
            for s, h in self._old.items():
                signal.signal(s, h)
        return False


def parse_type_overrides(items: Iterable[str]) -> dict[str, str]:
    """['/topic:pkg/msg/Type', ...] -> {'/topic': 'pkg/msg/Type'} (the type must be importable here)."""
    out = {}
    for it in items or ():
        topic, sep, msgtype = it.rpartition(":")
        if not sep or not topic or msgtype.count("/") != 2:
            raise InputError(f"--type {it!r}: expected TOPIC:pkg/msg/Type")
        try:
            bags.rclpy_class(msgtype)
        except (ImportError, AttributeError, ValueError):
            raise InputError(f"--type {it!r}: message type {msgtype} is not available here") from None
        out[topic] = msgtype
    return out


class Recorder:
    """Subscribes to ``topics`` as they appear and writes every message into ``writer``.

    ``poll()`` (call it regularly, e.g. between spins) subscribes to topics that now have publishers.
    ``max_messages`` bounds the total over all topics; ``done`` is True once it is reached.
    """

    def __init__(
        self,
        node,
        writer: bags.BagWriter,
        topics: Iterable[str],
        types: dict[str, str] | None = None,
        max_messages: int | None = None,
        depth: int = 100,
        clock: Callable[[], int] | None = None,
    ):
        self.node = node
        self.writer = writer
        self.topics = [node.resolve_topic_name(t) for t in dict.fromkeys(topics)]
        if not self.topics:
            raise InputError("record: no topics given")
        self.types = {node.resolve_topic_name(t): m for t, m in (types or {}).items()}
        self.max_messages = max_messages
        self.depth = int(depth)
        self.counts = {t: 0 for t in self.topics}
        self.msgtypes: dict[str, str] = {}
        self.errors: list[str] = []
        self._subs = {}
        self._clock = clock or (lambda: node.get_clock().now().nanoseconds)
        self._lock = threading.Lock()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    @property
    def done(self) -> bool:
        return self.max_messages is not None and self.total >= self.max_messages

    @property
    def waiting_for(self) -> list[str]:
        """Topics not subscribed yet (no publisher seen)."""
        return [t for t in self.topics if t not in self.msgtypes]

    def poll(self) -> list[str]:
        """Subscribe to the topics that have publishers now; returns the newly subscribed ones."""
        if not self.waiting_for:
            return []
        graph = dict(self.node.get_topic_names_and_types())
        new = []
        for topic in self.waiting_for:
            pubs = self.node.get_publishers_info_by_topic(topic)
            if not pubs:
                continue
            msgtype = self.types.get(topic)
            if msgtype is None:
                names = graph.get(topic) or sorted({p.topic_type for p in pubs})
                if not names:
                    continue
                if len(names) > 1:
                    self.node.get_logger().warning(f"{topic}: several types {names}; recording {names[0]}")
                msgtype = names[0]
            try:
                cls = bags.rclpy_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                if topic not in self.errors:
                    self.errors.append(topic)
                    self.node.get_logger().error(f"{topic}: type {msgtype} not available here: not recorded")
                continue
            qos = adapted_subscription_qos(pubs, self.depth)
            self.msgtypes[topic] = msgtype
            self._subs[topic] = self.node.create_subscription(
                cls, topic, lambda data, t=topic: self._on_message(t, data), qos, raw=True
            )
            new.append(topic)
        return new

    def _on_message(self, topic: str, data: bytes) -> None:
        with self._lock:
            if self.done or self.writer is None:
                return
            self.writer.write_raw(topic, self.msgtypes[topic], bytes(data), self._clock())
            self.counts[topic] += 1

    def close(self) -> None:
        """Stop subscriptions and close the bag (it is readable afterwards)."""
        with self._lock:
            for sub in self._subs.values():
                self.node.destroy_subscription(sub)
            self._subs.clear()
            if self.writer is not None:
                self.writer.close()
                self.writer = None


def record(
    session: RosSession,
    writer: bags.BagWriter,
    topics: Iterable[str],
    types: dict[str, str] | None = None,
    duration: float | None = None,
    max_messages: int | None = None,
    progress: Callable[[Recorder], None] | None = None,
    progress_every: float = 2.0,
) -> Recorder:
    """Record until ``duration`` seconds have passed, ``max_messages`` were written, or a stop was requested;
    the bag is closed on return (also on errors)."""
    rec = Recorder(session.node, writer, topics, types, max_messages)
    t_end = None if duration is None else time.monotonic() + duration
    last = time.monotonic()
    try:
        while not (session.stop_requested or rec.done or (t_end is not None and time.monotonic() >= t_end)):
            rec.poll()
            session.spin_once(0.05)
            if progress is not None and time.monotonic() - last >= progress_every:
                last = time.monotonic()
                progress(rec)
    finally:
        rec.close()
    return rec
