"""Compile lapnav's numba CPU kernels ahead of time (into numba's on-disk cache), so that the first frame a node
or a test processes does not pay the compilation (~10-30 s on a small CPU).

    python -m lapnav.warmup

Runs the default depth and fusion paths once on a tiny simulated sequence; scripts/setup.sh calls it. The nodes
call ``warm_depth`` / ``warm_fusion`` with their own configs before they subscribe, so that loading the cached
kernels, torch and OpenCV (seconds) happens before the first camera frame, not on it.
"""

from __future__ import annotations

import contextlib
import sys
import time


@contextlib.contextmanager
def _tiny_sequence():
    """Three 96x80 simulated frames for one warm-up. The tissue scene behind them (lapnav.sim.scene.make_scene,
    cached: ~120 MB of points and texture) is dropped from the cache afterwards unless it was there before, so a
    node does not keep it for its whole life."""
    from .sim import SimConfig, simulate
    from .sim.scene import make_scene

    had = make_scene.cache_info().currsize
    try:
        yield simulate(SimConfig(width=96, height=80, frames=3, motion="follow", seed=0))
    finally:
        if not had:
            make_scene.cache_clear()


def warm_depth(cfg=None) -> float:
    """Run the depth stage of ``cfg`` (default DepthConfig()) once on a tiny pair; returns seconds."""
    t0 = time.perf_counter()
    from .stereo.config import DepthConfig
    from .stereo.depth import DepthEstimator

    with _tiny_sequence() as seq:
        f = seq.frames[0]
        DepthEstimator(cfg or DepthConfig()).compute(f.left, f.right, seq.camera)
    return time.perf_counter() - t0


def warm_fusion(cfg=None) -> float:
    """Run fusion of ``cfg`` (default FusionConfig()) over three tiny frames (ground-truth depth); returns s."""
    t0 = time.perf_counter()
    import dataclasses

    from .fusion import Fusion, FusionConfig

    cfg = dataclasses.replace(cfg or FusionConfig(), prune_period=1)
    with _tiny_sequence() as seq:
        fusion = Fusion(cfg, seq.camera)
        for f in seq.frames:
            fusion.process(f.gt_depth, f.left, f.stamp)
    return time.perf_counter() - t0


def warm_fusion_at(cfg, camera) -> float:
    """Run a throwaway fusion of ``cfg`` over three synthetic frames of ``camera``'s size (a textured plane ~6 cm
    away, the camera moving 0.5 mm per frame): the first-time costs at that size (buffers, the relocalization
    keyframe's features and descriptor) are paid here, not on the first camera frame.
    Returns seconds."""
    t0 = time.perf_counter()
    import dataclasses

    import numpy as np

    from .fusion import Fusion

    w, h = camera.width, camera.height
    rng = np.random.default_rng(0)
    tex = rng.integers(40, 200, (h // 4 + 1, w // 4 + 1, 3)).astype(np.uint8)
    tex = np.repeat(np.repeat(tex, 4, 0), 4, 1)  # 4x4 px blocks
    fusion = Fusion(dataclasses.replace(cfg, prune_period=1), camera)
    for i in range(3):
        shift = 2 * i  # px: the texture moves with the camera
        img = tex[:h, shift : shift + w]
        img = np.ascontiguousarray(np.pad(img, ((0, 0), (0, w - img.shape[1]), (0, 0)), mode="edge"))
        depth = np.full((h, w), 0.06, np.float32)
        fusion.process(depth, img, 1.0 + 0.05 * i)
    return time.perf_counter() - t0


def warm_up() -> float:
    """Run the compiled code paths once; returns the seconds it took."""
    t0 = time.perf_counter()
    from .fusion import Fusion, FusionConfig
    from .stereo.config import DepthConfig
    from .stereo.depth import DepthEstimator

    est = DepthEstimator(DepthConfig())
    with _tiny_sequence() as seq:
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
