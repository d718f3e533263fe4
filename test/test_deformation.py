"""The embedded deformation graph (lapnav.fusion.deformation, ``FusionConfig(deform=True)``): the solve recovers a
smooth non-rigid field and leaves a rigid motion to the pose (the gauge), and on breathing tissue from the
simulator (exact ground truth: the current surface of every frame) fusion with it publishes the current surface
several times closer than rigid fusion, keeps the still camera's pose, and counts no deformation as
disagreement."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lapnav.fusion import Fusion, FusionConfig
from lapnav.fusion.config import DeformationConfig
from lapnav.fusion.deformation import DeformationGraph
from lapnav.geometry import inv_T
from lapnav.sim import SimConfig, simulate

W, H, F = 160, 128, 140.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


def _plane_maps(z_of):
    """Vertex / normal maps (3, H, W) of the surface z = z_of(x, y) seen from the origin along +z (solved by
    fixed-point iterations along each ray), normals of the plane z = const (the field is small)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rx, ry = (u - K[0, 2]) / F, (v - K[1, 2]) / F
    z = np.full_like(rx, 0.07)
    for _ in range(20):
        z = z_of(rx * z, ry * z)
    vert = np.stack([rx * z, ry * z, z]).astype(np.float32)
    nrm = np.zeros_like(vert)
    nrm[2] = -1.0
    return torch.from_numpy(vert), torch.from_numpy(nrm)


def _field(x, y):
    return 0.0015 * np.cos(2 * np.pi * x / 0.04) * np.cos(2 * np.pi * y / 0.05)


def _graph(cfg=None):
    g = DeformationGraph(cfg or DeformationConfig(deform=True))
    vert, nrm = _plane_maps(lambda x, y: 0.07 + 0 * x)
    pts = vert.numpy().reshape(3, -1).T[::7].astype(np.float64)
    g.add_nodes(pts, nrm.numpy().reshape(3, -1).T[::7].astype(np.float64))
    return g, (vert, nrm)


def test_solve_recovers_a_smooth_field():
    g, pred = _graph()
    assert 40 < g.num_nodes <= 600 and len(g.edges) > g.num_nodes
    cur, _ = _plane_maps(lambda x, y: 0.07 + _field(x, y))
    T = np.eye(4)
    for _ in range(6):
        g.solve(cur, T, pred, T, K)
    true = _field(g.pos[:, 0], g.pos[:, 1])
    est = g.displacement(g.pos)[:, 2]
    inner = (np.abs(g.pos[:, 0]) < 0.025) & (np.abs(g.pos[:, 1]) < 0.02)  # away from the view's border
    A = np.c_[np.ones(len(true)), g.pos[:, :2]]  # the gauge removes the field's plane: compare without it
    true = true - A @ np.linalg.lstsq(A, true, rcond=None)[0]
    err = np.sqrt(np.mean((est - true)[inner] ** 2))
    assert err < 0.25 * np.sqrt(np.mean(true[inner] ** 2)), err
    assert np.abs(g._rigid_modes().T @ g.d).max() < 1e-3 * np.abs(g.d).max() * g.num_nodes


def _run(seq, deform: bool, every: int = 6):
    f = Fusion(FusionConfig(deform=deform), seq.camera)
    T0 = seq.frames[0].gt_pose
    err, rmse, statuses = [], [], []
    for i, fr in enumerate(seq.frames):
        r = f.process(fr.gt_depth, fr.left, fr.stamp)
        statuses.append(r.status.value)
        if r.tracked:
            err.append(np.linalg.norm(r.T_map_cam[:3, 3] - (inv_T(T0) @ fr.gt_pose)[:3, 3]))
        if i > 0 and i % every == 0:
            p = f.surfel_arrays(f.cfg.association.confidence_stable)["positions"].astype(np.float64)
            p = p @ T0[:3, :3].T + T0[:3, 3]
            h, _, _ = seq.scene.sample_height(p[:, 0], p[:, 1])  # rest surface ...
            h = h + seq.deformation.field(p[:, 0], p[:, 1], fr.stamp)  # ... moved to this frame (z only)
            rmse.append(np.sqrt(np.nanmean((p[:, 2] - h) ** 2)))
    return f, np.array(err), float(np.mean(rmse)), statuses


@pytest.fixture(scope="module")
def breathing():
    cfg = SimConfig(
        width=320, height=256, frames=48, motion="still", seed=0, breathing_amplitude=0.0015, heartbeat=0.0004
    )
    return simulate(cfg)


def test_still_camera_current_surface_and_pose(breathing):
    """The map published as the current surface: several times closer to it than rigid fusion's; the still
    camera's pose error smaller; the saved map (to_map_data) stays in the rest shape."""
    f_r, e_r, m_r, s_r = _run(breathing, False)
    f_d, e_d, m_d, s_d = _run(breathing, True)
    assert all(s in ("ok", "initialised") for s in s_r + s_d)
    assert m_d < 0.5 * m_r, (m_d, m_r)
    assert np.sqrt(np.mean(e_d**2)) < 0.9 * np.sqrt(np.mean(e_r**2)), (e_d, e_r)
    g = f_d.deformation
    assert 50 < g.num_nodes <= 600 and np.abs(g.d).max() > 2e-4
    rest = f_d.to_map_data().positions.astype(np.float64)
    cur = f_d.surfel_arrays(f_d.cfg.association.confidence_stable)["positions"].astype(np.float64)
    assert np.allclose(cur, rest + g.displacement(rest), atol=1e-6)


def test_rigid_motion_is_not_deformation():
    """A rigid flight (moving camera, no breathing) with the graph: the poses as good as rigid fusion's (within
    0.05 mm) and the displacements stay near 0 (the gauge gives rigid motion to the pose)."""
    seq = simulate(SimConfig(width=320, height=256, frames=36, motion="follow", seed=0))
    _, e_r, _, _ = _run_rigid(seq, False)
    f, e_d, _, s_d = _run_rigid(seq, True)
    assert all(s in ("ok", "initialised") for s in s_d)
    assert np.sqrt(np.mean(e_d**2)) < np.sqrt(np.mean(e_r**2)) + 5e-5
    assert np.abs(f.deformation.d).max() < 3e-4


def _run_rigid(seq, deform: bool):
    f = Fusion(FusionConfig(deform=deform), seq.camera)
    T0 = seq.frames[0].gt_pose
    err, statuses = [], []
    for fr in seq.frames:
        r = f.process(fr.gt_depth, fr.left, fr.stamp)
        statuses.append(r.status.value)
        err.append(np.linalg.norm(r.T_map_cam[:3, 3] - (inv_T(T0) @ fr.gt_pose)[:3, 3]))
    return f, np.array(err), None, statuses


def test_strong_breathing_is_not_disagreement():
    """+-4 mm: every frame tracked with the graph, the model checks' agreement as high as on a rigid flight."""
    cfg = SimConfig(width=320, height=256, frames=30, motion="still", seed=0, breathing_amplitude=0.004)
    seq = simulate(cfg)
    f = Fusion(FusionConfig(deform=True), seq.camera)
    agree = []
    for fr in seq.frames:
        r = f.process(fr.gt_depth, fr.left, fr.stamp)
        assert r.tracked, r.message
        if r.status.value == "ok":
            agree.append(r.metrics.model_agreement)
    assert min(agree) > 0.95 and f.deformation.num_nodes > 0
    assert FusionConfig().deform is False and Fusion(FusionConfig(), seq.camera).deformation is None
