"""Reading a live viewer's .rrd back (tests, checks): the rows of each entity as plain Python values."""

from __future__ import annotations

from pathlib import Path


def read_rrd(path: str | Path) -> dict[str, list[dict]]:
    """{entity path: rows}, each row {column: value} (``Transform3D:translation``, ``Points3D:positions``, the
    ``stamp`` / ``time`` timelines, ...), rows in file order; static rows have no timeline columns."""
    from rerun.chunk import RrdReader

    out: dict[str, list[dict]] = {}
    for chunk in RrdReader(str(path)).stream():
        rows = chunk.to_record_batch().to_pylist()
        out.setdefault(str(chunk.entity_path), []).extend(rows)
    return out
