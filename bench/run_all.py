"""Run every benchmark in bench/ (bench_*.py) one after the other; each prints its own table and figures
(ratios against the baseline it measures in the same run). Extra arguments are passed to every script."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    failed = []
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"\n=== {script.name} ===", flush=True)
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, str(script), *sys.argv[1:]])
        print(f"=== {script.name}: exit {r.returncode} in {time.perf_counter() - t0:.0f} s ===", flush=True)
        if r.returncode:
            failed.append(script.name)
    if failed:
        print("failed: " + ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
