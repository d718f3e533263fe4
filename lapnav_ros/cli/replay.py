"""Publish every topic of a bag on live topics with its timing (docs/interfaces.md: input bags).

Images go out with sensor-data QoS (best effort, keep-last), everything else reliable; the bag's serialized
bytes are published as they are. Ends (exit 0) after the last message, or on Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import sys
import time

from ..replay import GRAPH_TOPICS  # the topics the nodes publish to each other: --wait-graph waits on them

COMMAND = "replay"
HELP = "publish a bag's topics on live ROS topics with the bag's timing"


def add_arguments(p) -> None:
    p.add_argument("bag", metavar="BAG", help="rosbag2 directory or .mcap file")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0; 2 = twice as fast)")
    p.add_argument(
        "--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds of the bag (default 0)"
    )
    p.add_argument("--loop", action="store_true", help="play the bag again and again until stopped")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics (default: all)")
    p.add_argument(
        "--wait-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="before playing, wait until every image topic (every topic if the bag has no images) "
        "has at least N matched subscribers (default 0: start at once)",
    )
    p.add_argument(
        "--wait-topics",
        nargs="+",
        metavar="TOPIC",
        help="topics whose subscribers --wait-subscribers counts (default: the stereo image topics "
        "of the bag, else all its image topics, else all its topics)",
    )
    p.add_argument(
        "--wait-graph",
        action="store_true",
        help="before playing, wait until the lapnav graph is connected end to end: its internal topics ("
        + ", ".join(GRAPH_TOPICS)
        + ") each have a publisher and a subscriber, and every subscriber of a replayed topic is matched "
        "(with --wait-subscribers N, that wait comes first)",
    )
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="give up waiting for subscribers after S seconds, exit 1 (default 60; 0 = wait forever)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=0.5,
        metavar="S",
        help="after the last message, wait up to S seconds for delivery (default 0.5)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args) -> int:
    from lapnav.errors import InputError
    from lapnav_ros.record import RosSession
    from lapnav_ros.replay import BagPlayer, BagSource, ReplayOptions

    opts = ReplayOptions(
        rate=args.rate, start_offset=args.start_offset, loop=args.loop, topics=args.topics, linger=args.linger
    )
    opts.validate()
    if args.wait_subscribers < 0:
        raise InputError(f"--wait-subscribers must be >= 0, got {args.wait_subscribers}")
    source = BagSource(args.bag, args.topics)
    say = (lambda *a: None) if args.quiet else (lambda s: print(f"replay: {s}", file=sys.stderr, flush=True))
    dur = source.duration_ns / 1e9
    say(
        f"{args.bag}: {len(source.topics)} topics, {source.message_count} messages, {dur:.2f} s"
        f" (rate {opts.rate:g}, start {opts.start_offset:g} s{', loop' if opts.loop else ''})"
    )
    with RosSession("lapnav_replay") as ros:
        player = BagPlayer(ros.node, source, opts)
        stop, limit = (lambda: ros.stop_requested), args.wait_timeout or None
        waits = []  # (what is waited for, the wait, the error when it times out), in this order
        if args.wait_subscribers > 0:
            topics = args.wait_topics or player.wait_topics
            waits.append(
                (
                    f"{args.wait_subscribers} subscriber(s) on {', '.join(topics)}",
                    lambda: player.wait_for_subscribers(args.wait_subscribers, limit, stop, topics),
                    lambda: (
                        f"no {args.wait_subscribers} subscriber(s) after {args.wait_timeout:g} s "
                        f"(matched: {player.matched()})"
                    ),
                )
            )
        if args.wait_graph:
            waits.append(
                (
                    f"the graph ({', '.join(GRAPH_TOPICS)})",
                    lambda: player.wait_for_graph(GRAPH_TOPICS, limit, stop),
                    lambda: (
                        f"graph not connected after {args.wait_timeout:g} s "
                        f"(waiting on: {', '.join(player.graph_waiting_on(GRAPH_TOPICS))})"
                    ),
                )
            )
        for what, wait, error in waits:
            say(f"waiting for {what}")
            if not wait():
                if ros.stop_requested:
                    say("stopped before playing")
                    return 0
                print(f"lapnav replay: error: {error()}", file=sys.stderr)
                return 1

        def progress(k, t, p):
            say(f"{k} messages, bag t={t:.2f}/{dur:.2f} s" + (f", pass {p + 1}" if opts.loop else ""))

        t0 = time.monotonic()
        n = player.run(lambda: ros.stop_requested, progress)
        how = "stopped by signal" if ros.stop_requested else "done"
        say(f"{how}: published {n} messages in {time.monotonic() - t0:.2f} s")
    return 0
