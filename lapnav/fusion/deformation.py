"""Deforming tissue (breathing, heartbeat, instrument pushes): an embedded deformation graph over the surfel map,
estimated every frame with the camera pose (``FusionConfig(deform=True)``; issue 31).

The map is kept in its REST shape (the shape the tissue had when it was fused first); the graph says where the
tissue is now. Its nodes are sampled over the map (``deform_node_spacing`` apart, at most ``deform_max_nodes``,
added as the map grows), each with the surface normal there and a displacement d_k along it. A rest point p moves
to p + D(p), D(p) = sum_k w_k(p) d_k n_k over its ``deform_neighbours`` nearest nodes (Gaussian weights of
sigma = the spacing, normalised). Per frame (lapnav.fusion.fusion):

1. the model's prediction at the last pose (rest shape) is moved by D, and the rigid odometry (ICP + photometric,
   unchanged) tracks the frame against that CURRENT surface: the pose is the camera relative to the rest shape,
   so breathing no longer has to be explained by moving the camera;
2. with that pose, the displacements are solved (one weighted linear least-squares problem, a few hundred
   unknowns): each sampled frame point's distance along the model normal from the rest model point it sees is
   the data (Huber-weighted, points farther than ``deform_max_residual`` ignored); neighbouring nodes move alike
   (``deform_smoothness``, as-rigid-as-possible for displacements along the normals: a graph Laplacian);
   a node's displacement stays near its last (``deform_temporal``); the displacements' mean over the nodes is 0
   (the gauge: a common translation of the tissue is the camera's motion, not a deformation);
3. ``deform_refine_pose``: the odometry runs again against the surface moved by the new displacements;
4. the model checks compare the frame moved back to the rest shape with the model (deformation is not
   disagreement), and the frame is fused moved back to the rest shape.

The texture's rigid alignment is what separates a camera rotation from a tilt of the tissue (a deformation along
the normals moves the texture in the image only by parallax), and the gauge separates a camera translation from
the tissue's mean displacement: the simulator's ground truth removes the same mean (lapnav.sim.deformation).
Localization uses the rest shape (the saved map); ``Fusion.surfel_arrays`` (and /lapnav/surfels) gives the
current surface.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

COARSE = 8  # px: the displacement field of an image is evaluated every COARSE pixels and interpolated
GAUGE = 1e4  # weight of the zero-mean gauge
HUBER = 1.345


class DeformationGraph:
    def __init__(self, cfg):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.pos = np.zeros((0, 3))  # node rest positions (map frame)
        self.nrm = np.zeros((0, 3))  # unit normals
        self.d = np.zeros(0)  # node displacements along their direction (m)
        self.d_last = np.zeros(0)  # the previous frame's (the velocity's start)
        self.dir = np.zeros((0, 3))  # node directions: the normals smoothed over 2 x the spacing
        self.tree: cKDTree | None = None
        self.edges = np.zeros((0, 2), np.int64)
        self.spacing = float(self.cfg.deform_node_spacing)
        self.last_solve: dict = {}
        self._samplers: dict = {}
        self._L = None  # the graph Laplacian (rebuilt when nodes are added)

    @property
    def num_nodes(self) -> int:
        return len(self.d)

    # ------------------------------------------------------------------ nodes
    def add_nodes(self, points: np.ndarray, normals: np.ndarray) -> int:
        """Nodes where ``points`` (rest, map frame; with their normals) are farther than 0.7 x the spacing from
        every node (one per voxel of the spacing); a new node starts at the displacement the graph gives there.
        Returns how many were added."""
        ok = np.isfinite(points).all(axis=1) & np.isfinite(normals).all(axis=1)
        points, normals = np.asarray(points, float)[ok], np.asarray(normals, float)[ok]
        room = int(self.cfg.deform_max_nodes) - self.num_nodes
        if len(points) == 0 or room <= 0:
            return 0
        key = np.floor(points / self.spacing).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        cand, cn = points[first], normals[first]
        if self.tree is not None:
            dist, _ = self.tree.query(cand)
            far = dist > 0.7 * self.spacing
            cand, cn = cand[far], cn[far]
        if len(cand) == 0:
            return 0
        if len(cand) > room:
            pick = np.linspace(0, len(cand) - 1, room).astype(np.int64)
            cand, cn = cand[pick], cn[pick]
        n_old = self.num_nodes
        d0 = self.displacement(cand) if n_old else np.zeros((len(cand), 3))  # the field there now
        cn = cn / np.maximum(np.linalg.norm(cn, axis=1, keepdims=True), 1e-12)
        old_vec = self.d[:, None] * self.dir
        self.pos = np.vstack([self.pos, cand])
        self.nrm = np.vstack([self.nrm, cn])
        self.tree = cKDTree(self.pos)
        if self.cfg.deform_direction == "normal":  # the normals smoothed over 2 x the spacing
            dirs = np.array([self.nrm[i].mean(axis=0) for i in self.tree.query_ball_point(self.pos, 2 * self.spacing)])
        else:  # one direction: the map's mean normal
            dirs = np.repeat(self.nrm.mean(axis=0)[None], len(self.pos), axis=0)
        dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-12)
        # every node keeps its displacement vector's component along its (re-smoothed) direction
        vec = np.vstack([old_vec, d0])
        self.d = np.einsum("nc,nc->n", vec, dirs)
        self.d_last = np.concatenate(
            [np.einsum("nc,nc->n", self.d_last[:, None] * self.dir, dirs[:n_old]), self.d[n_old:]]
        )
        self.dir = dirs
        self._L = None
        k = min(7, self.num_nodes)
        dist, nn = self.tree.query(self.pos, k=k)
        nn, dist = nn.reshape(len(self.pos), k), dist.reshape(len(self.pos), k)
        i = np.repeat(np.arange(len(self.pos)), k - 1)
        j = nn[:, 1:].reshape(-1)
        keep = dist[:, 1:].reshape(-1) < 2.5 * self.spacing
        e = np.sort(np.stack([i[keep], j[keep]], -1), axis=1)
        self.edges = np.unique(e, axis=0) if len(e) else np.zeros((0, 2), np.int64)
        return len(cand)

    def weights(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices (P, k), weights (P, k)) of the nodes moving each rest point; rows of zeros far from every node."""
        k = min(int(self.cfg.deform_neighbours), self.num_nodes)
        P = len(points)
        if self.tree is None or P == 0 or k == 0:
            return np.zeros((P, max(k, 1)), np.int64), np.zeros((P, max(k, 1)))
        dist, idx = self.tree.query(points, k=k)
        dist, idx = dist.reshape(P, k), idx.reshape(P, k)
        s = self.spacing
        w = np.exp(-0.5 * (dist / s) ** 2) * (dist < 3 * s)
        tot = w.sum(axis=1, keepdims=True)
        w = np.where(tot > 1e-9, w / np.maximum(tot, 1e-12), 0.0)
        return idx, w

    def displacement(self, points: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """D (P, 3) of rest points (map frame), of the displacements ``d`` (default: the graph's)."""
        if self.num_nodes == 0:
            return np.zeros((len(points), 3))
        d = self.d if d is None else d
        idx, w = self.weights(points)
        return np.einsum("pk,pkc->pc", w * d[idx], self.dir[idx])

    # ------------------------------------------------------------------ images
    def begin_frame(self) -> None:
        """Forget the samplers of the last frame (``field_image``'s ``key``)."""
        self._samplers = {}

    def field_image(self, vertex: torch.Tensor, T_map_cam: np.ndarray, K: np.ndarray, d=None, key=None) -> np.ndarray:
        """D in the camera frame at every pixel of a vertex map ((3, H, W), camera frame, rest or current shape:
        D is smooth), evaluated every COARSE px (an invalid pixel there: at the map's median depth along its ray)
        and interpolated -> (H, W, 3) float32. ``key``: the coarse points' node weights are kept under it until
        ``begin_frame`` (the same view, other displacements)."""
        _, H, W = vertex.shape
        sampler = self._samplers.get(key) if key is not None else None
        if sampler is None or sampler[0] != self.num_nodes:
            c = COARSE
            v = vertex[:, c // 2 :: c, c // 2 :: c].cpu().numpy().astype(np.float64)
            h, w = v.shape[1:]
            z = v[2]
            ok = np.isfinite(z) & (z > 0)
            if not ok.any():
                return np.zeros((H, W, 3), np.float32)
            zm = float(np.median(z[ok]))
            vv, uu = np.mgrid[c // 2 : c // 2 + c * h : c, c // 2 : c // 2 + c * w : c][:, :h, :w].astype(np.float64)
            ray = np.stack([(uu - K[0, 2]) / K[0, 0] * zm, (vv - K[1, 2]) / K[1, 1] * zm, np.full_like(uu, zm)])
            v = np.where(ok[None], v, ray).reshape(3, -1).T
            R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
            idx, wts = self.weights(v @ R.T + t)
            sampler = (self.num_nodes, idx, wts, (self.dir[idx] @ R), (h, w))  # node directions in the camera
            if key is not None:
                self._samplers[key] = sampler
        _, idx, wts, dir_c, (h, w) = sampler
        d = self.d if d is None else d
        Dc = np.einsum("pk,pkc->pc", wts * d[idx], dir_c).reshape(h, w, 3).astype(np.float32)
        return cv2.resize(Dc, (W, H), interpolation=cv2.INTER_LINEAR)

    @staticmethod
    def _moved(vertex: torch.Tensor, field: np.ndarray, sign: float) -> torch.Tensor:
        _, H, W = vertex.shape
        f = field if field.shape[:2] == (H, W) else cv2.resize(field, (W, H), interpolation=cv2.INTER_LINEAR)
        ft = torch.from_numpy(np.ascontiguousarray(f.transpose(2, 0, 1))).to(vertex.device, vertex.dtype)
        ok = torch.isfinite(vertex[2]) & (vertex[2] > 0)
        return torch.where(ok[None], vertex + sign * ft, vertex)

    def move_prediction(self, prediction: list, T_map_cam: np.ndarray, K: np.ndarray, d=None, key=None) -> list:
        """The model's rest-shape prediction (per level (vertex, normal), camera frame) moved by the displacements
        ``d`` (default: the graph's; normals kept: the field is smooth)."""
        if self.num_nodes == 0:
            return prediction
        field = self.field_image(prediction[0][0], T_map_cam, K, d, key)
        return [(self._moved(v, field, 1.0), n) for v, n in prediction]

    def rest_levels(self, levels: list, T_map_cam: np.ndarray, K: np.ndarray, d=None, key=None) -> list:
        """A frame's pyramid (current surface) moved back by the displacements ``d`` (default: the graph's, to
        the rest shape; vertices only)."""
        import dataclasses

        if self.num_nodes == 0:
            return levels
        field = self.field_image(levels[0].vertex, T_map_cam, K, d, key)
        return [dataclasses.replace(lv, vertex=self._moved(lv.vertex, field, -1.0)) for lv in levels]

    def rest_vertex(self, vertex: torch.Tensor, T_map_cam: np.ndarray, K: np.ndarray, key=None) -> torch.Tensor:
        if self.num_nodes == 0:
            return vertex
        return self._moved(vertex, self.field_image(vertex, T_map_cam, K, key=key), -1.0)

    # ------------------------------------------------------------------ the estimate
    def _laplacian(self):
        N = self.num_nodes
        if len(self.edges) == 0:
            return sparse.csr_matrix((N, N))
        i, j = self.edges[:, 0], self.edges[:, 1]
        ones = np.ones(len(i))
        W = sparse.csr_matrix((np.concatenate([ones, ones]), (np.concatenate([i, j]), np.concatenate([j, i]))), (N, N))
        return (sparse.diags(np.asarray(W.sum(axis=1)).reshape(-1)) - W).tocsr()

    def _rigid_modes(self) -> np.ndarray:
        """(N, 6): the nodes' displacements (along their directions) of a unit translation along x, y, z and a unit
        rotation about x, y, z (about their centroid): the gauge keeps the graph's displacements orthogonal to
        them, so a rigid motion of the tissue is the camera's relative to it, never a deformation."""
        p = (self.pos - self.pos.mean(axis=0)) / 0.03  # rotations scaled to ~ a translation over the view
        return np.concatenate([self.dir, np.cross(p, self.dir)], axis=1)  # u.e_j, u.(e_j x p) = e_j.(p x u)

    def solve(self, cur_vertex, T_map_cur: np.ndarray, pred, T_map_prev: np.ndarray, K: np.ndarray) -> dict:
        """Displacements from the frame's points (level 0 vertex map, current surface, camera frame) at
        ``T_map_cur`` against the rest model predicted at ``T_map_prev`` (level 0 (vertex, normal)); figures."""
        cfg = self.cfg
        if self.num_nodes == 0:
            return {}
        s = int(cfg.deform_stride)
        pc = cur_vertex[:, ::s, ::s].cpu().numpy().reshape(3, -1).T.astype(np.float64)
        pc = pc[np.isfinite(pc).all(axis=1) & (pc[:, 2] > 0)]
        T_pc = np.linalg.inv(T_map_prev) @ T_map_cur
        pp = pc @ T_pc[:3, :3].T + T_pc[:3, 3]
        pv, pn = (a.cpu().numpy() for a in pred)
        _, H, W = pv.shape
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(K[0, 0] * pp[:, 0] / pp[:, 2] + K[0, 2])
            v = np.round(K[1, 1] * pp[:, 1] / pp[:, 2] + K[1, 2])
        ok = (pp[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        iu, iv = u[ok].astype(np.int64), v[ok].astype(np.int64)
        q, n, p = pv[:, iv, iu].T.astype(np.float64), pn[:, iv, iu].T.astype(np.float64), pp[ok]
        good = q[:, 2] > 0
        q, n, p = q[good], n[good], p[good]
        Rp, tp = T_map_prev[:3, :3], T_map_prev[:3, 3]
        qm, nm, pm = q @ Rp.T + tp, n @ Rp.T, p @ Rp.T + tp
        r = np.einsum("ij,ij->i", nm, pm - qm)
        idx, w = self.weights(qm)
        a = w * np.einsum("pc,pkc->pk", nm, self.dir[idx])  # d r / d d_k
        keep = (np.abs(r - (a * self.d[idx]).sum(axis=1)) < cfg.deform_max_residual) & (w.sum(axis=1) > 0)
        r, a, idx = r[keep], a[keep], idx[keep]
        N = self.num_nodes
        if len(r) < 20:
            return {"points": int(len(r))}
        if self._L is None or self._L.shape[0] != N:
            self._L = self._laplacian()
        P, k = idx.shape
        J = sparse.csr_matrix((a.reshape(-1), (np.repeat(np.arange(P), k), idx.reshape(-1))), shape=(P, N))
        scale = N / P  # the data: ~ one unit per node seen by its share of the points
        d_prev = self.d.copy()
        d = d_prev
        reg = cfg.deform_smoothness * self._L + cfg.deform_temporal * sparse.identity(N, format="csr")
        U = np.sqrt(GAUGE / N) * self._rigid_modes()
        for _ in range(2):  # IRLS (Huber on the residual's robust scale)
            e = r - J @ d
            sigma = max(1.4826 * float(np.median(np.abs(e - np.median(e)))), 2e-5)
            rw = np.minimum(1.0, HUBER * sigma / np.maximum(np.abs(e), 1e-12)) * scale
            Jw = J.multiply(rw[:, None]).tocsr()
            b = Jw.T @ r + cfg.deform_temporal * d_prev
            # (A_s + U U^T) d = b by Woodbury over a sparse LU of A_s (no BLAS threads)
            try:
                lu = splu((J.T @ Jw + reg).tocsc())
            except RuntimeError:
                return {"points": int(len(r))}
            x, Y = lu.solve(b), lu.solve(U)
            d = x - Y @ np.linalg.lstsq(np.eye(U.shape[1]) + U.T @ Y, U.T @ x, rcond=None)[0]
        self.d = d
        self.last_solve = {"points": int(len(r)), "sigma": sigma, "max_mm": 1e3 * float(np.abs(d).max())}
        return self.last_solve
