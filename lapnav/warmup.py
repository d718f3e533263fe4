"""Compile lapnav's numba CPU kernels ahead of time (into numba's on-disk cache), so that the first frame a node
or a test processes does not pay the compilation (~10-30 s on a small CPU).

    python -m lapnav.warmup

Runs the default depth and fusion paths once on a tiny simulated sequence; scripts/setup.sh calls it.
"""
from __future__ import annotations

import sys
import time


def warm_up() -> float:
    """Run the compiled code paths once; returns the seconds it took."""
    t0 = time.perf_counter()
    from .fusion import Fusion, FusionConfig
    from .sim import SimConfig, simulate
    from .stereo.config import DepthConfig
    from .stereo.depth import DepthEstimator
    seq = simulate(SimConfig(width=96, height=80, frames=3, motion="follow", seed=0))
    est = DepthEstimator(DepthConfig())
    fusion = Fusion(FusionConfig(prune_period=1), seq.camera)
    for f in seq.frames:
        depth = est.compute(f.left, f.right, seq.camera).depth
        fusion.process(depth, f.left, f.stamp)
    return time.perf_counter() - t0


def main() -> int:
    print(f"[warmup] compiled CPU kernels in {warm_up():.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
