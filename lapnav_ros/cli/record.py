"""Record live topics into an MCAP bag (rosbag2 directory, readable by rosbags, mcap and ``ros2 bag``).

Types come from the ROS graph or from ``--type TOPIC:pkg/msg/Type``; each topic is subscribed once it has a
publisher, with a QoS compatible with it. Stops after ``--duration`` seconds, after ``--max-messages``
messages, or on Ctrl-C / SIGTERM, and always closes the bag so that it stays readable (exit 0).
"""

from __future__ import annotations

import sys

COMMAND = "record"
HELP = "record live topics into an MCAP bag"


def add_arguments(p) -> None:
    p.add_argument("topics", nargs="+", metavar="TOPIC", help="topics to record")
    p.add_argument("-o", "--output", required=True, metavar="OUT_BAG", help="output bag directory")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: until Ctrl-C / SIGTERM)",
    )
    p.add_argument(
        "--max-messages", type=int, default=None, metavar="N", help="stop after N messages in total over all topics"
    )
    p.add_argument(
        "--type",
        action="append",
        default=[],
        metavar="TOPIC:pkg/msg/Type",
        help="message type of a topic (default: from the ROS graph); may be repeated",
    )
    p.add_argument("--overwrite", action="store_true", help="replace OUT_BAG if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    from pathlib import Path

    from lapnav.errors import InputError
    from lapnav_ros.bags import BagWriter
    from lapnav_ros.record import RosSession, parse_type_overrides, record

    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0 s, got {args.duration}")
    if args.max_messages is not None and args.max_messages < 1:
        raise InputError(f"--max-messages must be >= 1, got {args.max_messages}")
    out = Path(args.output)
    if out.exists() and not args.overwrite:
        raise InputError(f"{out}: exists (use --overwrite to replace it)")
    types = parse_type_overrides(args.type)
    say = (lambda *a: None) if args.quiet else (lambda s: print(f"record: {s}", file=sys.stderr, flush=True))

    def progress(rec):
        waiting = rec.waiting_for
        say(f"{rec.total} messages" + (f"; waiting for publishers on {', '.join(waiting)}" if waiting else ""))

    with RosSession("lapnav_record") as ros:
        with BagWriter(out, overwrite=True, keep_partial=True) as writer:
            say(f"recording {', '.join(args.topics)} into {out}")
            rec = record(ros, writer, args.topics, types, args.duration, args.max_messages, progress)
        why = "signal" if ros.stop_requested else "max messages" if rec.done else "duration"
        counts = ", ".join(f"{t}: {n}" for t, n in rec.counts.items())
        say(f"stopped ({why}): wrote {rec.total} messages to {out} ({counts})")
        if rec.waiting_for:
            say(f"never saw a publisher on: {', '.join(rec.waiting_for)}")
    return 0
