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


# message types whose CDR payload starts with a std_msgs/Header (its stamp: int32 sec, uint32 nanosec)
HEADER_FIRST_TYPES = frozenset(
    {
        "sensor_msgs/msg/Image",
        "sensor_msgs/msg/CameraInfo",
        "sensor_msgs/msg/PointCloud2",
        "geometry_msgs/msg/PoseStamped",
        "stereo_msgs/msg/DisparityImage",
        "nav_msgs/msg/Path",
    }
)


def shift_serialized_stamp(data: bytes, shift_ns: int) -> bytes:
    """The serialized (CDR) bytes of a message that starts with a std_msgs/Header (HEADER_FIRST_TYPES), with its
    header stamp moved by ``shift_ns`` (a looped replay's later passes: stamps keep increasing). Other fields are
    left as they are (a Path's poses keep their own stamps)."""
    import struct

    if len(data) < 12 or data[0] != 0:
        raise ValueError("not a CDR-encapsulated message")
    fmt = "<iI" if data[1] & 1 else ">iI"
    sec, nsec = struct.unpack_from(fmt, data, 4)
    t = sec * 1_000_000_000 + nsec + int(shift_ns)
    if t < 0:
        raise ValueError("shifted stamp before 1970")
    out = bytearray(data)
    struct.pack_into(fmt, out, 4, t // 1_000_000_000, t % 1_000_000_000)
    return bytes(out)


def serialized_stamp_ns(data: bytes) -> int:
    """The header stamp (integer ns) of a serialized (CDR) message that starts with a std_msgs/Header
    (HEADER_FIRST_TYPES), read without deserializing it: a subscriber that keeps few of many frame-sized
    messages (the live viewer) looks at the stamp first."""
    import struct

    if len(data) < 12 or data[0] != 0:
        raise ValueError("not a CDR-encapsulated message")
    sec, nsec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return sec * NS + nsec
