"""One source of truth per parameter: a config dataclass field declared with :func:`param` carries its default,
unit, range, documentation and whether a running node applies it live.

    min_depth: float = param(0.02, "nearest depth searched", unit="m", live=True)

Everything else is derived from these fields: the params/*.yaml files (generated and checked by
``python -m lapnav_ros.params_doc``), the ROS parameter descriptors of the nodes (lapnav_ros.node_base) and the
typed loading of a params file (lapnav.config). Changing a default is a one-line change of the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any


def param(
    default,
    doc: str,
    *,
    unit: str = "",
    range: tuple | None = None,
    live: bool = False,
    section: str = "",
):
    """A dataclass field with its documentation.

    ``unit``: printed before the doc ("m: nearest depth ..."); ``range``: closed (lo, hi) the config validates,
    stated in the ROS descriptor; ``live``: a running node applies a new value to its next input (all other
    parameters are read-only once the node runs); ``section``: a heading printed above this field in the
    params file (the first field of a group)."""
    meta = {"doc": doc, "unit": unit, "range": range, "live": live, "section": section}
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    name: str
    default: Any
    doc: str
    unit: str = ""
    range: tuple | None = None
    live: bool = False
    section: str = ""

    @property
    def description(self) -> str:
        """The one-line text of the params file comment and the ROS descriptor."""
        doc = self.doc or self.name
        text = f"{self.unit}: {doc}" if self.unit else doc
        if self.range is not None:
            text += f" (range {self.range[0]}..{self.range[1]})"
        return text


def specs(cls) -> list[ParamSpec]:
    """The parameters of config dataclass ``cls``, in field order. A field declared without :func:`param` has
    no doc (its description is its name; :func:`undocumented` lists it, and the params files are not generated
    while there is one)."""
    out = []
    for f in dataclasses.fields(cls):
        if "doc" in f.metadata:
            m = f.metadata
            out.append(ParamSpec(f.name, f.default, m["doc"], m["unit"], m["range"], m["live"], m["section"]))
        else:
            out.append(ParamSpec(f.name, f.default, ""))
    return out


def undocumented(cls) -> list[str]:
    """``Class.field`` of every field of ``cls`` not declared with :func:`param`."""
    return [f"{cls.__name__}.{s.name}" for s in specs(cls) if not s.doc]


def yaml_value(v) -> str:
    """``v`` as a YAML scalar that rcl's params-file parser and PyYAML read back with the same type (floats
    always with a dot and a signed exponent, strings quoted)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        r = repr(v)
        if "e" in r:
            m, e = r.split("e")
            m = m if "." in m else m + ".0"
            return f"{m}e{int(e):+d}"  # PyYAML (YAML 1.1) needs the dot and the sign
        return r
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    raise TypeError(f"no params-file form for {type(v).__name__} {v!r}")


def key_width(*classes) -> int:
    """The column of the comments in the params-file lines of ``classes`` (at most 36)."""
    return min(36, max(len(s.name) + len(yaml_value(s.default)) + 3 for c in classes for s in specs(c)))


def section_lines(cls, indent: str = "    ", heading: str = "", width: int = 0) -> list[str]:
    """The params-file lines of ``cls``'s parameters (``key: default  # description``), with its section
    headings; ``heading`` is printed first (e.g. for a second config sharing a node's section); comments start
    at column ``width`` (default :func:`key_width`)."""
    items = specs(cls)
    width = width or key_width(cls)
    lines = [f"{indent}# --- {heading} ---"] if heading else []
    for s in items:
        if s.section:
            lines.append(f"{indent}# --- {s.section} ---")
        kv = f"{s.name}: {yaml_value(s.default)}"
        lines.append(f"{indent}{kv.ljust(width)} # {s.description}")
    return lines


def validate(cfg) -> None:
    """Every numeric parameter of config dataclass instance ``cfg`` within its range: the declared ``range``
    (closed), else finite and >= 0 (no lapnav parameter is negative or infinite unless its range says so). The one
    check for every way a config is made (params files, ROS parameters at start-up and set_parameters, the offline
    pipeline, Python): each config's ``__post_init__`` calls it first. ValueError naming the parameter."""
    for f in dataclasses.fields(cfg):
        if "doc" not in f.metadata:
            continue
        v = getattr(cfg, f.name)
        vals = tuple(v) if isinstance(v, (tuple, list)) else (v,)
        if not vals or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in vals):
            continue
        rng = f.metadata.get("range")
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                raise ValueError(f"{f.name} must be a finite number, got {x}")
            if rng is None and x < 0:
                raise ValueError(f"{f.name} must be >= 0, got {x}")
            if rng is not None and not rng[0] <= x <= rng[1]:
                raise ValueError(f"{f.name} must lie in [{rng[0]}, {rng[1]}], got {x}")
