"""Generate (or check) params/*.yaml from the config dataclasses, their one source of truth.

    python -m lapnav_ros.params_doc           # rewrite params/*.yaml
    python -m lapnav_ros.params_doc --check   # exit 1 naming the files that are out of date

Each file is a ROS 2 params file (``/**/<node>: ros__parameters: {...}``) listing every parameter of the node's
stage config and node config with its default and its documentation (lapnav.params.param), the same text the
node's parameter descriptors carry.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lapnav.config import PARAMS_DIR
from lapnav.params import key_width, section_lines, undocumented

from .node_params import ParamsFile, params_files


def _qualname(cls) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def render(pf: ParamsFile) -> str:
    """The text of params file ``pf``."""
    sources = " and ".join(_qualname(c) for c in (pf.stage, pf.node) if c is not None)
    lines = [f"# {t}" for t in pf.title.splitlines()]
    lines += [
        f"# Generated from {sources}",
        "# by `python -m lapnav_ros.params_doc`: edit the fields there, not this file. The values are the defaults;",
        "# a params file of your own (--params-file, run-bag --params DIR) may list only the keys it changes.",
        f"{pf.key}:",
        "  ros__parameters:",
    ]
    width = key_width(*(c for c in (pf.stage, pf.node) if c is not None))
    lines += section_lines(pf.stage, width=width)
    if pf.node is not None:
        lines += section_lines(pf.node, heading=f"node ({_qualname(pf.node)})", width=width)
    return "\n".join(lines) + "\n"


def stale_files(params_dir: Path = PARAMS_DIR) -> list[str]:
    """The params files in ``params_dir`` whose text differs from the generated one (or that are missing)."""
    out = []
    for pf in params_files().values():
        path = Path(params_dir) / pf.file
        if not path.is_file() or path.read_text() != render(pf):
            out.append(str(path))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lapnav_ros.params_doc", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 when a file is out of date")
    ap.add_argument("--dir", type=Path, default=PARAMS_DIR, help="params directory (default: the repository's)")
    args = ap.parse_args(argv)
    missing = [n for pf in params_files().values() for c in (pf.stage, pf.node) if c for n in undocumented(c)]
    if missing:
        print(f"not declared with lapnav.params.param (no doc): {', '.join(sorted(set(missing)))}", file=sys.stderr)
        return 2
    if args.check:
        stale = stale_files(args.dir)
        for f in stale:
            print(f"{f}: out of date; run python -m lapnav_ros.params_doc", file=sys.stderr)
        return 1 if stale else 0
    for pf in params_files().values():
        path = args.dir / pf.file
        text = render(pf)
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
