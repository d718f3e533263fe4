"""Ablation of the number N of retrieved map frames (paper Table VI): localizes QUERY_BAG against MAP_DIR for
each N and tabulates recall@(2 mm, 1.5 deg), mean errors and runtime. Writes OUT_DIR/ablation.json and .md."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lapnav.errors import InputError

from .localize_bag import load_localizer, loc_T_world_map, localize_queries, summarize

COMMAND = "localize-ablation"
HELP = "Table VI: localization recall / error / runtime for N = 3, 5, 10 retrieved frames"


def add_arguments(p):
    p.add_argument("map_dir", help="map directory")
    p.add_argument("query_bag", help="input bag with ground-truth poses")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--n", type=int, nargs="+", default=[3, 5, 10], help="values of N")
    p.add_argument("--params", default=None, help="params directory")
    p.add_argument("--every", type=int, default=1, help="use every k-th frame only")


def run(args) -> int:
    if any(n < 1 for n in args.n):
        raise InputError("--n: every N must be >= 1")
    loc, _cfg = load_localizer(args.map_dir, args.params)
    T_wm = loc_T_world_map(args.map_dir)
    rows = []
    for n in args.n:
        results, gt = localize_queries(loc, args.query_bag, args.every, n, label=f"N={n}: ")
        if gt is None or T_wm is None:
            raise InputError(
                f"{args.query_bag if gt is None else args.map_dir}: the ablation needs ground-truth "
                "poses in the bag and T_world_map in the map"
            )
        section, runtime, _ = summarize(results, gt, T_wm, n)
        rows.append(
            {
                "N": n,
                **section,
                "runtime_ms": runtime["localize"],
                "coarse_ms": runtime["localize_coarse"],
                "fine_ms": runtime["localize_fine"],
            }
        )
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(rows, indent=1))
    lines = [
        "| N | recall@(2mm,1.5deg) % | success % | mean trans err (mm) | mean rot err (deg) | runtime (ms) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['N']} | {100 * r['recall_2mm_1.5deg']:.2f} | {100 * r['success_rate']:.1f} | "
            f"{r['trans_err_mm_mean']:.3f} | {r['rot_err_deg_mean']:.3f} | {r['runtime_ms']:.1f} |"
        )
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out / 'ablation.json'}", file=sys.stderr)
    return 0
