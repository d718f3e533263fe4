"""Fusion on the simulator (textured tissue height field, specular shading, sensor noise) with SGBM stereo depth
and with ground-truth depth, scored with lapnav.metrics against the simulator's exact poses and surface."""

import numpy as np
import pytest

from lapnav.fusion import Fusion, FusionConfig
from lapnav.metrics import reconstruction_errors, trajectory_errors


@pytest.fixture(scope="module")
def seq():
    from lapnav.sim import SimConfig, simulate

    return simulate(SimConfig(width=320, height=256, frames=20, motion="random", seed=2))


def fuse(seq, depths):
    f = Fusion(FusionConfig(), seq.camera)
    res = [f.process(d, fr.left, fr.stamp) for fr, d in zip(seq.frames, depths)]
    tr = trajectory_errors(
        [r.T_map_cam if r.tracked else None for r in res], np.stack([fr.gt_pose for fr in seq.frames])
    )
    rec = reconstruction_errors(
        f.surfel_arrays(f.cfg.confidence_stable)["positions"],
        seq.gt_points,
        np.asarray(tr["T_world_map"]),
        max_points=30000,
    )
    return res, tr, rec


def test_sim_ground_truth_depth(seq):
    res, tr, rec = fuse(seq, [fr.gt_depth for fr in seq.frames])
    assert all(r.tracked for r in res)
    assert tr["ate_mm"] < 0.05 and tr["rre_deg"] < 0.01
    assert rec["rmse_mm"] < 0.3  # the GT cloud is a 0.5 mm grid: its own sampling floor is ~0.2 mm


def test_sim_stereo_depth(seq):
    from lapnav.stereo.config import DepthConfig
    from lapnav.stereo.depth import DepthEstimator

    est = DepthEstimator(DepthConfig())
    depths = [est.compute(fr.left, fr.right, seq.camera).depth for fr in seq.frames]
    res, tr, rec = fuse(seq, depths)
    assert all(r.tracked for r in res), [r.status for r in res]
    assert tr["ate_mm"] < 0.5
    assert rec["rmse_mm"] < 1.0
