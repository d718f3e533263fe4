"""``lapnav`` command line. Sub-commands are the modules of this package that define COMMAND, HELP,
add_arguments(parser) and run(args); only the module of the command being run is imported (its COMMAND and
HELP are read from the source for the listing), so `lapnav sim` does not pay for torch.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the problem, no traceback).
"""

from __future__ import annotations

import argparse
import ast
import importlib
import sys
from pathlib import Path

from lapnav.errors import LapnavError

HERE = Path(__file__).resolve().parent


def command_table() -> dict[str, tuple[str, str]]:
    """{command: (module name, help)} from the sources of this package."""
    table = {}
    for src in sorted(HERE.glob("*.py")):
        if src.stem.startswith("_") or src.stem == "main":
            continue
        consts = {}
        for node in ast.parse(src.read_text()).body:
            if (
                isinstance(node, ast.Assign)
                and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name)
                and node.targets[0].id in ("COMMAND", "HELP")
                and isinstance(node.value, ast.Constant)
            ):
                consts[node.targets[0].id] = node.value.value
        if "COMMAND" in consts:
            table[consts["COMMAND"]] = (src.stem, consts.get("HELP", ""))
    return table


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; the sub-command ``command`` (if given and known) gets its full arguments."""
    parser = argparse.ArgumentParser(
        prog="lapnav",
        description="lapnav: stereo laparoscope reconstruction and "
        "localization tools (interfaces: docs/interfaces.md in the lapnav repository)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in sorted(command_table().items()):
        if name == command:
            mod = importlib.import_module(f"lapnav_ros.cli.{module}")
            p = sub.add_parser(
                name,
                help=help_,
                description=(mod.__doc__ or help_).strip(),
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
        else:
            sub.add_parser(name, help=help_)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        rc = args._run(args)
    except KeyboardInterrupt:
        print(f"lapnav {args.command}: interrupted", file=sys.stderr)
        return 130
    except (LapnavError, ValueError, OSError) as e:
        # ValueError covers msg_adapters.AdapterError; OSError covers missing/unreadable files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"lapnav {args.command}: error: {msg}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
