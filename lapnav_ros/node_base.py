"""What every lapnav node shares: typed config from ROS parameters, drop-with-a-reason logging, a guarded
callback wrapper (bad input never kills a node), newest-input workers with counted drops, /diagnostics, and a
main() that creates and releases resources explicitly."""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import sys
import time
import traceback
from collections.abc import Callable
from typing import TypeVar

import cv2
import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from lapnav.errors import LapnavError

from .diagnostics import NodeStats, status_values
from .newest import NewestWorker

C = TypeVar("C")


def ensure_local_ros_env() -> None:
    """LOCALHOST discovery unless the user chose another range (or static peers), with the Fast DDS profile
    that fits it (lapnav_ros/discovery.py): nothing leaves this machine unless asked to; frame-sized buffers
    kept for reuse by the allocator (lapnav_ros/allocator.py)."""
    from .allocator import keep_frame_buffers
    from .discovery import apply

    apply(os.environ)
    keep_frame_buffers()


TRIM_PERIOD = 10.0  # s between giving the allocator's free pages back (with /diagnostics)


class LapnavNode(Node):
    """rclpy Node with ``declare_config`` and ``drop``."""

    def __init__(self, name: str):
        super().__init__(name)
        self._drop_counts: dict[str, int] = {}
        self.dropped = 0
        self.stats = NodeStats()
        self._workers: list[NewestWorker] = []
        self._stale_logged = (time.monotonic(), 0)
        self._pub_diag = None
        self._t_trim = float("-inf")  # when publish_diagnostics last gave free memory back (monotonic s)
        self._trim_ms = float("nan")
        self._configs: list = []
        self._on_set_registered = False

    @staticmethod
    def use_opencv_threads(n: int) -> None:
        """OpenCV's worker threads for this process: ``n`` (a node's ``opencv_threads``), 0 = OpenCV's default (one
        per core)."""
        if n > 0:
            cv2.setNumThreads(int(n))

    # ------------------------------------------------------------------ newest-input work and diagnostics
    def newest_worker(self, what: str, fn: Callable, workers: int = 1) -> NewestWorker:
        """``workers`` threads running ``fn`` (guarded) on the newest submitted input; replaced inputs are
        counted as stale drops and logged at a throttled rate."""
        w = NewestWorker(
            self.guarded(what, fn),
            name=f"{self.get_name()}-{what}",
            on_stale=lambda: self._stale(what),
            on_done=self.stats.processed,
            workers=workers,
        )
        self._workers.append(w)
        return w

    def _stale(self, what: str) -> None:
        self.stats.dropped("stale")
        t0, n0 = self._stale_logged
        now = time.monotonic()
        if now - t0 >= 10.0:
            n = self.stats.drops["stale"]
            self.get_logger().info(
                f"dropped {n - n0} stale {what}s in the last {now - t0:.0f} s (the stage works "
                f"on the newest input; {n} in all)"
            )
            self._stale_logged = (now, n)

    def count_input(self, topic: str, fn: Callable) -> Callable:
        """A subscription callback that counts the message on ``topic`` before handing it to ``fn``."""
        key = self.resolve_topic_name(topic)

        def cb(msg):
            self.stats.received(key)
            fn(msg)

        return cb

    def warm_up(self, what: str, fn: Callable, *args) -> None:
        """Run a stage once on a tiny synthetic input before subscribing (loads cached kernels, torch, OpenCV),
        so that the first camera frame is not seconds late. A failure is logged, not fatal."""
        try:
            self.get_logger().info(f"{what} warmed up in {fn(*args):.1f} s")
        except Exception as e:  # noqa: BLE001 - the real input may still work
            self.get_logger().warning(f"{what} warm-up failed ({type(e).__name__}: {e}); the first frame pays it")

    def synced_input(self, sync, i: int, topic: str) -> Callable:
        """Subscription callback feeding input ``i`` of a StampSynchronizer: counts the message, and counts
        (and logs, throttled) the messages the synchroniser discarded without a partner. ``topic`` may be
        relative: it is counted (and logged) under its resolved name."""
        topic = self.resolve_topic_name(topic)

        def add(msg):
            before = sync.dropped
            sync.add(i, msg)
            n = sync.dropped - before
            if n > 0:
                self.stats.dropped("unmatched", n)
                total = self.stats.drops["unmatched"]
                if total <= n or total // 100 != (total - n) // 100:
                    self.get_logger().info(
                        f"{total} message(s) dropped without a partner of the same stamp so far (latest on {topic})"
                    )

        return self.count_input(topic, add)

    def start_diagnostics(self, period: float) -> None:
        """Publish /diagnostics (DiagnosticArray) every ``period`` s (0 = never)."""
        if period <= 0:
            return
        from diagnostic_msgs.msg import DiagnosticArray

        from lapnav_ros.qos import RELIABLE_QOS

        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", RELIABLE_QOS)
        self.create_timer(period, self.guarded("diagnostics", self.publish_diagnostics))

    def publish_diagnostics(self) -> None:
        from msg_adapters.diagnostics import make_diagnostics

        from .allocator import heap_figures, release_free_memory

        now = time.monotonic()
        if now - self._t_trim >= TRIM_PERIOD:
            # freed frame-sized buffers are kept for reuse by every thread's arena (allocator.keep_frame_buffers);
            # what accumulates beyond them is given back here, so that a node's memory stays flat over hours
            self._t_trim = now
            release_free_memory()
            self._trim_ms = (time.monotonic() - now) * 1e3
        snap = self.stats.snapshot()
        values = status_values(snap)
        values.update({k: f"{v:.1f}" for k, v in heap_figures().items()})  # memory: a leak or the allocator's
        values["heap_trim_ms"] = f"{self._trim_ms:.1f}"
        msg = make_diagnostics(
            self.get_clock().now().to_msg(),
            f"lapnav/{self.get_name()}",
            self.get_name(),
            snap["level"],
            snap["state"],
            values,
        )
        self._pub_diag.publish(msg)

    def stop_workers(self) -> None:
        for w in self._workers:
            w.stop()

    def declare_config(self, cls: type[C], prefix: str = "") -> C:
        """Declare one ROS parameter per dataclass field (the field default is the parameter default) and
        return the dataclass filled with the values (params file overrides applied by rclpy).

        Each descriptor is built from the field's declaration (lapnav.params.param): its documentation, the
        range the config validates and read_only unless the node applies the parameter live. set_parameters on
        a live parameter is validated by the config itself (a value it rejects is refused with its reason) and
        then applied to the running node."""
        from lapnav.params import specs

        values, live = {}, set()
        overrides = getattr(self, "_parameter_overrides", {})  # rclpy: the params file's values by name
        for spec in specs(cls):
            default = list(spec.default) if isinstance(spec.default, tuple) else spec.default
            if spec.live:
                live.add(spec.name)
            nested = f"{prefix}{spec.group}.{spec.name}"  # a params file that nests the parameter in its group
            if spec.group and nested in overrides and prefix + spec.name not in overrides:
                default = overrides[nested].value
            p = self.declare_parameter(prefix + spec.name, default, descriptor(spec))
            v = p.value
            if isinstance(spec.default, tuple) and isinstance(v, (list, tuple)):
                v = tuple(v)
            values[spec.name] = v
        cfg = cls(**values)
        self._configs.append((cfg, prefix, live))
        if not self._on_set_registered:
            self.add_on_set_parameters_callback(self._on_set_parameters)
            self._on_set_registered = True
        return cfg

    def _on_set_parameters(self, params):
        """Validate a set_parameters request against the configs and apply it live (or refuse it whole)."""
        from rcl_interfaces.msg import SetParametersResult

        from lapnav.params import flat_names

        changes: dict[int, dict] = {}
        for prm in params:
            for i, (cfg, prefix, live) in enumerate(self._configs):
                name = prm.name[len(prefix) :] if prm.name.startswith(prefix) else None
                if name is not None and name in flat_names(type(cfg)):
                    v = prm.value
                    if isinstance(getattr(cfg, name), tuple) and isinstance(v, (list, tuple)):
                        v = tuple(v)
                    if name not in live:  # read_only already refuses these; kept for undeclared overrides
                        return SetParametersResult(
                            successful=False,
                            reason=f"{prm.name} cannot change while the node runs (set it at start-up)",
                        )
                    changes.setdefault(i, {})[name] = v
        candidates = {}
        for i, ch in changes.items():
            cfg = self._configs[i][0]
            try:
                candidates[i] = dataclasses.replace(cfg, **ch)  # the config's own validation
                self.validate_live(candidates[i])
            except (LapnavError, ValueError, TypeError) as e:
                return SetParametersResult(successful=False, reason=f"rejected: {_one_line(e)}")
        lock = getattr(self, "_lock", None)
        with lock if lock is not None else _NoLock():
            for i, ch in changes.items():
                cfg = self._configs[i][0]
                for k, v in ch.items():
                    setattr(cfg, k, v)  # the running stage reads it at next use
        for ch in changes.values():
            self.get_logger().info("parameters applied live: " + ", ".join(f"{k}={v!r}" for k, v in ch.items()))
        return SetParametersResult(successful=True)

    def validate_live(self, cfg) -> None:
        """Node-specific check of a changed config before it is applied (raise ValueError); none by default."""

    def drop(self, what: str, reason: str, kind: str = "invalid") -> None:
        """Log (throttled per reason) that a message was dropped and why; counted on /diagnostics as ``kind``
        (``invalid``: a bad message; ``no_camera_info``: a good one that came before its camera_info;
        ``not_tracked``: a good frame fusion could not pose: lost or skipped, with its reason)."""
        self.dropped += 1
        self.stats.dropped(kind)
        key = re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "N", f"{what}: {reason}")  # one count per kind of reason: bounded
        n = self._drop_counts.get(key, 0) + 1
        self._drop_counts[key] = n
        if n <= 3 or n % 50 == 0:
            self.get_logger().warning(f"dropped {what}: {reason}" + (f" ({n} times)" if n > 1 else ""))

    def guarded(self, what: str, fn: Callable) -> Callable:
        """Wrap a callback: a LapnavError/ValueError is a bad message (dropped with its reason); any other
        exception is logged with its traceback and the node keeps running."""

        def wrapper(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except (LapnavError, ValueError) as e:
                self.drop(what, str(e))
            except Exception as e:  # noqa: BLE001 - a node must survive its inputs
                self.get_logger().error(f"{what}: {type(e).__name__}: {e}\n{traceback.format_exc(limit=5)}")
                self.dropped += 1

        return wrapper


def descriptor(spec) -> ParameterDescriptor:
    """The ROS descriptor of a lapnav.params.ParamSpec: its description, range and read-only flag."""
    d = ParameterDescriptor(
        description=spec.description,
        read_only=not spec.live,
        additional_constraints="applied live to the next input"
        if spec.live
        else "read-only while the node runs: set it in the params file or with -p",
    )
    if spec.range is not None:
        lo, hi = spec.range
        if isinstance(spec.default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        elif isinstance(spec.default, int) and not isinstance(spec.default, bool):
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def run_node(factory: Callable[[], Node], args=None) -> int:
    """Init rclpy, spin the node until SIGINT/SIGTERM, stop its workers, destroy it and shut down.

    SIGINT and SIGTERM are handled by lapnav itself (rclpy's own handlers are not installed), whatever their
    disposition at start-up: a node started in the background by a shell (SIGINT ignored there) still stops on
    ``kill -INT`` and exits 0 without a traceback. A bad start-up parameter (a config that does not validate,
    an unknown backend, a parameter of the wrong type) is a one-line error on stderr and exit code 2."""
    ensure_local_ros_env()
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    name = "lapnav"
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    status = 0
    try:
        try:
            node = factory()
        except Exception as e:  # noqa: BLE001 - start-up: a bad parameter or resource is the user's to fix
            if not _is_startup_error(e):
                raise
            print(f"{_node_name(factory)}: error: {_one_line(e)}", file=sys.stderr, flush=True)
            return 2
        name = node.get_name()
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while rclpy.ok() and not stop["flag"]:
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            stop_workers = getattr(node, "stop_workers", None)
            if stop_workers:
                stop_workers()
            close = getattr(node, "close", None)
            if close:
                try:
                    close()
                except Exception as e:  # noqa: BLE001 - e.g. fusion_node's final save failed: exit 1
                    print(f"{name}: error while closing: {_one_line(e)}", file=sys.stderr, flush=True)
                    status = 1
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, h in old.items():
            signal.signal(sig, h)
    return status


class _NoLock:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _is_startup_error(e: BaseException) -> bool:
    """A failure of a node's constructor that is a bad parameter (or resource), not a bug."""
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, ParameterException

    return isinstance(
        e,
        (
            LapnavError,
            ValueError,
            TypeError,
            OSError,
            ParameterException,
            InvalidParameterTypeException,
            InvalidParameterValueException,
        ),
    )


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _node_name(factory) -> str:
    n = getattr(factory, "__name__", "lapnav")
    return "".join("_" + c.lower() if c.isupper() else c for c in n).lstrip("_") if n.endswith("Node") else n
