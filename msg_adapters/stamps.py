"""builtin_interfaces/Time <-> float seconds."""
from builtin_interfaces.msg import Time


def stamp_to_sec(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def sec_to_stamp(t: float) -> Time:
    ns = int(round(float(t) * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def make_header(stamp, frame_id: str):
    from std_msgs.msg import Header
    if not isinstance(stamp, Time):
        stamp = sec_to_stamp(0.0 if stamp is None else stamp)
    return Header(stamp=stamp, frame_id=frame_id)
