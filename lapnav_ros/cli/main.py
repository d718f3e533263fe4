"""``lapnav`` command line. Sub-commands are discovered from the modules of this package.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the problem, no traceback).
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from lapnav.errors import LapnavError


def _commands():
    import lapnav_ros.cli as pkg
    mods = []
    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name.startswith("_") or info.name == "main":
            continue
        mod = importlib.import_module(f"lapnav_ros.cli.{info.name}")
        if hasattr(mod, "COMMAND") and hasattr(mod, "run"):
            mods.append(mod)
    return sorted(mods, key=lambda m: m.COMMAND)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lapnav", description="lapnav: stereo laparoscope reconstruction and "
                                     "localization tools (see ../shared/CONTRACT.md §3)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _commands():
        p = sub.add_parser(mod.COMMAND, help=mod.HELP, description=(mod.__doc__ or mod.HELP).strip())
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        rc = args._run(args)
    except KeyboardInterrupt:
        print("lapnav: interrupted", file=sys.stderr)
        return 130
    except (LapnavError, ValueError, OSError) as e:
        # ValueError covers msg_adapters.AdapterError; OSError covers missing/unreadable files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"lapnav {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
