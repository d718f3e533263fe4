"""Stereo test scenes of exactly known depth: textured planes ray-cast into a rectified pair, and the random-
texture pair of constant disparity of the node tests."""

from __future__ import annotations

import cv2
import numpy as np

from lapnav.camera import StereoCamera

W, H = 480, 384
B = 0.0043
F = 0.81 * W


def plane_texture(seed=0, n=1024):
    """Tissue-like (reddish, low-contrast) multi-scale texture, n x n."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((n, n), np.float32)
    for cells, amp in ((8, 1.0), (32, 0.6), (128, 0.4), (512, 0.25)):
        acc += amp * cv2.resize(
            rng.standard_normal((cells, cells)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC
        )
    acc = (acc - acc.mean()) / acc.std()
    rgb = np.stack([150 + 40 * acc, 60 + 25 * acc, 70 + 20 * acc], -1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def render_plane(cam: StereoCamera, normal, dist, tex, extent=0.12):
    """Left/right images and the left depth of the plane n·X = dist (camera frame, metres), textured with
    ``tex`` laid over X, Y in [-extent/2, extent/2]."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, np.ones_like(xs)], -1)
    out = []
    for centre in (np.zeros(3), np.array([cam.baseline, 0.0, 0.0])):
        t = (dist - n @ centre) / (rays @ n)
        pts = centre + t[..., None] * rays
        u = ((pts[..., 0] / extent + 0.5) * tex.shape[1]).astype(np.float32)
        v = ((pts[..., 1] / extent + 0.5) * tex.shape[0]).astype(np.float32)
        out.append((cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), pts[..., 2]))
    (left, depth), (right, _) = out
    return left, right, depth.astype(np.float32)


def box_in_front_of_plane(cam: StereoCamera):
    """(left, right) rendered pair of a textured box at 5 cm in front of a tilted plane at 9 cm: occlusion holes,
    a depth edge and the left band, for whole-path comparisons."""
    bl, br, _ = render_plane(cam, (0.2, 0, 1), 0.09, plane_texture(8))
    fl, fr, _ = render_plane(cam, (0, 0, 1), 0.05, plane_texture(9))
    box = np.zeros((cam.height, cam.width), bool)
    box[100:250, 220:330] = True
    box_r = np.roll(box, -int(round(cam.fx * B / 0.05)), axis=1)
    return np.where(box[..., None], fl, bl), np.where(box_r[..., None], fr, br)


def node_camera(w=160, h=128):
    """The rectified camera of the node tests (160 x 128 px, f = 140 px, B = 4.3 mm)."""
    return StereoCamera.rectified(w, h, 140.0, 140.0, w / 2, h / 2, 0.0043)


def textured_pair(w=160, h=128, disp=12):
    """A random-texture rectified pair with ``disp`` px disparity everywhere."""
    rng = np.random.default_rng(0)
    base = (rng.random((h, w + disp)) * 255).astype(np.uint8)
    base = cv2.GaussianBlur(base, (3, 3), 0)
    left = np.repeat(base[:, :w, None], 3, 2)  # left(x) = B(x)
    right = np.repeat(base[:, disp : disp + w, None], 3, 2)  # right(x) = B(x + d): left x matches right x - d
    return np.ascontiguousarray(left), np.ascontiguousarray(right)
