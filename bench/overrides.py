"""``--set KEY=VALUE`` (and ``--variants``, sets of them) for the benches: fields of a stage's config dataclass set in
the configurations a bench runs (bench_depth: DepthConfig; bench_relocalize, bench_gaps, bench_model_check:
FusionConfig)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lapnav.params import flat_names  # noqa: E402


def add_set_option(ap: argparse.ArgumentParser, cls: type, example: str) -> None:
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"a {cls.__name__} field of the configurations benched, e.g. {example}; repeatable",
    )


def parse_overrides(ap: argparse.ArgumentParser, cls: type, items: list[str]) -> dict:
    """{field: value} of ``--set`` items, each converted to the field's type (exits 2 through ``ap.error`` on a
    bad item or a configuration the dataclass refuses)."""
    overrides = {}
    default = cls()
    names = set(flat_names(cls))  # the parameters by their flat names (a grouped config's too)
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            ap.error(f"--set: expected KEY=VALUE with KEY a {cls.__name__} field, got {item!r}")
        kind = type(getattr(default, key))
        try:
            overrides[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
        except ValueError:
            ap.error(f"--set {key}: {value!r} is not a {kind.__name__}")
    try:
        cls(**overrides)
    except ValueError as e:
        ap.error(f"--set: {e}")
    return overrides


def parse_variants(ap: argparse.ArgumentParser, cls: type, text: str) -> dict:
    """{label: cls instance} of a ``--variants`` text: ';'-separated sets of KEY=VALUE,... (each as
    ``parse_overrides``; an empty set is the defaults, labelled "default")."""
    out = {}
    for v in (v.strip() for v in text.split(";")):
        out[v or "default"] = cls(**parse_overrides(ap, cls, [x for x in v.split(",") if x]))
    return out
