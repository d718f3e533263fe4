"""diagnostic_msgs/DiagnosticArray from (name, level, message, values) and back (for probes and tests)."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .stamps import make_header


def make_diagnostics(
    stamp, name: str, hardware_id: str, level: int, message: str, values: dict[str, str]
) -> DiagnosticArray:
    st = DiagnosticStatus(
        level=bytes([int(level)]),
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()],
    )
    return DiagnosticArray(header=make_header(stamp, ""), status=[st])


def diagnostics_to_dict(msg: DiagnosticArray) -> dict[str, dict]:
    """{status name: {"level": int, "message": str, "values": {key: value}}}."""
    out = {}
    for st in msg.status:
        lvl = st.level
        lvl = lvl[0] if isinstance(lvl, (bytes, bytearray)) else int(lvl)
        out[st.name] = {"level": int(lvl), "message": st.message, "values": {kv.key: kv.value for kv in st.values}}
    return out
