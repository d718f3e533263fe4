"""Small synthetic laparoscopic scenes for the localization tests (used until/beside lapnav.sim): a textured,
gently curved tissue height field seen by a downward-looking camera; exact GT pose and depth."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from lapnav.camera import StereoCamera
from lapnav.frames import StereoFrame
from lapnav.geometry import make_T

TEX_RES = 0.00005  # m per texture pixel
TEX_HALF = 0.07  # texture covers [-TEX_HALF, TEX_HALF]^2 (m)


class Scene:
    def __init__(self, seed: int):
        rng = np.random.default_rng(seed)
        n = int(2 * TEX_HALF / TEX_RES)
        tex = np.zeros((n, n), np.float32)
        for s, a in ((8, 0.5), (32, 0.3), (128, 0.25), (512, 0.2)):
            tex += a * cv2.resize(rng.standard_normal((s, s)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
        tex = (tex - tex.min()) / (tex.max() - tex.min())
        rgb = np.stack([0.55 + 0.4 * tex, 0.2 + 0.3 * tex, 0.2 + 0.25 * tex], 2)
        for _ in range(60):  # vessels
            p = rng.uniform(0, n, 2)
            pts = [p.copy()]
            ang = rng.uniform(0, 2 * np.pi)
            for _ in range(30):
                ang += rng.normal(0, 0.3)
                p = p + 60 * np.array([np.cos(ang), np.sin(ang)])
                pts.append(p.copy())
            col = (0.35, 0.05, 0.08) if rng.random() < 0.5 else (0.7, 0.5, 0.5)
            cv2.polylines(rgb, [np.array(pts, np.int32)], False, col, int(rng.integers(3, 12)), cv2.LINE_AA)
        rgb += 0.05 * rng.standard_normal((n, n, 1)).astype(np.float32)
        self.texture = np.clip(rgb * 255, 0, 255).astype(np.float32)
        self.amp = rng.uniform(0.003, 0.006, 3)
        self.freq = rng.uniform(30, 90, (3, 2))
        self.phase = rng.uniform(0, 2 * np.pi, (3, 2))

    def height(self, x, y):
        z = np.full_like(x, 0.08)
        for a, f, p in zip(self.amp, self.freq, self.phase):
            z += a * np.sin(f[0] * x + p[0]) * np.cos(f[1] * y + p[1])
        return z

    def render(self, camera: StereoCamera, T_world_cam: np.ndarray):
        K = camera.K
        h, w = camera.height, camera.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
        dw = d @ R.T
        t = (0.08 - c[2]) / dw[..., 2]
        for _ in range(12):
            p = c + t[..., None] * dw
            t = (self.height(p[..., 0], p[..., 1]) - c[2]) / dw[..., 2]
        p = c + t[..., None] * dw
        mx = ((p[..., 0] + TEX_HALF) / TEX_RES).astype(np.float32)
        my = ((p[..., 1] + TEX_HALF) / TEX_RES).astype(np.float32)
        # prefilter for the footprint of one pixel (~depth/f per px)
        scale = float(np.median(t) / K[0, 0] / TEX_RES)
        tex = self.texture if scale < 1.5 else cv2.GaussianBlur(self.texture, (0, 0), 0.5 * scale)
        img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        shade = np.clip(1.25 - 6.0 * (t - 0.04), 0.4, 1.2)[..., None]  # light at the camera
        img = np.clip(img * shade, 0, 255).astype(np.uint8)
        return img, t.astype(np.float32)


def camera(width=320, height=256) -> StereoCamera:
    f = 0.9 * width
    return StereoCamera.rectified(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, 0.005)


def look_pose(pos, yaw=0.0, tilt=(0.0, 0.0)) -> np.ndarray:
    R = Rotation.from_euler("zxy", [yaw, tilt[0], tilt[1]]).as_matrix()
    return make_T(R, pos)


def trajectory(motion: str, frames: int, seed: int) -> list[np.ndarray]:
    """Camera poses (T_world_cam) over the centre of the scene; one seed = one scene, motions overlap."""
    rng = np.random.default_rng(seed * 7 + hash(motion) % 1000)
    s = np.linspace(0, 1, frames)
    poses = []
    for k in s:
        if motion == "loop":  # the mapping motion: a wide lawnmower sweep at mid height
            row = np.floor(k * 3.999)
            fx = k * 4 - row
            x = -0.012 + 0.024 * (fx if row % 2 == 0 else 1 - fx)
            y = -0.012 + 0.008 * row + 0.008 * (fx if False else 0)
            pos, yaw, tilt = (x, y, 0.03), 0.15 * np.sin(6 * k), (0.05 * np.sin(5 * k), 0.05 * np.cos(4 * k))
        elif motion == "zoom_in":
            pos, yaw, tilt = (0.004, -0.003, 0.022 + 0.016 * k), 0.1, (0.03, -0.02)
        elif motion == "zoom_out":
            pos, yaw, tilt = (-0.005, 0.004, 0.04 - 0.016 * k), -0.1, (-0.02, 0.03)
        elif motion == "follow":
            pos, yaw, tilt = (-0.01 + 0.02 * k, 0.002, 0.032), 0.05, (0.0, 0.04)
        elif motion == "random":
            pos = (rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.025, 0.036))
            yaw, tilt = rng.uniform(-0.3, 0.3), tuple(rng.uniform(-0.08, 0.08, 2))
        else:
            raise ValueError(motion)
        poses.append(look_pose(pos, yaw, tilt))
    return poses


def photometric(img: np.ndarray, rng, gain=(0.7, 1.3), gamma=(0.8, 1.2), blur_max=1.2) -> np.ndarray:
    x = (img.astype(np.float32) / 255.0) ** rng.uniform(*gamma) * rng.uniform(*gain)
    s = rng.uniform(0, blur_max)
    x = np.clip(x * 255, 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(x, (0, 0), s) if s > 0.3 else x


def sequence(motion: str, frames: int, seed: int, width=320, height=256, photometric_rng=None, scene=None):
    scene = scene or Scene(seed)
    cam = camera(width, height)
    out = []
    for i, T in enumerate(trajectory(motion, frames, seed)):
        img, depth = scene.render(cam, T)
        if photometric_rng is not None:
            img = photometric(img, photometric_rng)
        out.append(StereoFrame(i / 30.0, img, None, T, depth, i))
    return cam, out
