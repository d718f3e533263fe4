"""builtin_interfaces/Time <-> float seconds <-> integer nanoseconds (the one place these conversions live)."""

from builtin_interfaces.msg import Time

NS = 1_000_000_000


def stamp_to_sec(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def stamp_to_ns(stamp) -> int:
    """A Time in integer nanoseconds (an exact key: stamps are matched by equality)."""
    return int(stamp.sec) * NS + int(stamp.nanosec)


def ns_to_sec(ns: int) -> float:
    """Integer nanoseconds as float seconds, the same float as stamp_to_sec of that stamp."""
    return float(ns // NS) + float(ns % NS) * 1e-9


def sec_to_ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def sec_to_stamp(t: float) -> Time:
    ns = sec_to_ns(t)
    return Time(sec=ns // NS, nanosec=ns % NS)


def make_header(stamp, frame_id: str):
    from std_msgs.msg import Header

    if not isinstance(stamp, Time):
        stamp = sec_to_stamp(0.0 if stamp is None else stamp)
    return Header(stamp=stamp, frame_id=frame_id)
