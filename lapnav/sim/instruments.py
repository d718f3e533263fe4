"""Laparoscopic instruments in the simulated view (``SimConfig(instruments=N)``, ``lapnav sim --instruments N``).

Each instrument is a straight shaft (5-8 mm diameter, black plastic or metal) that enters the body through a fixed
port (a world point above the tissue, outside every view of the flight), a short metal wrist and two metal jaws
hinged at the tip that open and close. Its motion is its own: it pivots about the port, inserts and retracts
(tip = port + insertion x shaft direction), rolls about its axis and works its jaws, driven by slow random signals
(periods of seconds) and by a coverage controller; the camera and the tissue do not carry it.

Geometry and rendering are exact: a shaft and a wrist are finite cylinders with flat caps, a jaw is an oriented
box; every pixel centre's ray is intersected analytically (float64) with every part of every instrument, for the
left and for the right camera of the rig (the same world geometry), and the nearest hit wins. The instruments are
composited over the tissue with a z-buffer: an instrument pixel is one whose instrument depth is in front of the
tissue depth (or where no tissue is seen), so an instrument behind a tissue fold is hidden. Shading is
Blinn-Phong with the light at the rig centre (the endoscope's light guide, as the tissue's): near-black plastic
with a weak broad highlight, metal with a sharp strong one, the tissue's inverse-square fall-off and auto-exposure
distance, then the same camera response (vignetting, gain, gamma, blur, noise) as the tissue. No shadows: with
the light at the camera they fall (almost) behind the instrument itself.

Motion (``plan_instruments``, computed once per flight, so any frame can be rendered alone): the port of
instrument k lies 90-120 mm from where the flight looks, 60-90 mm above the tissue, on the right / left / lower
side of the view (k = 0, 1, 2, jittered), and outside every view of the flight. Every frame the tip (the jaw
hinge) aims at a point of the image of a smoothed copy of the camera (poses low-passed over ~0.7 s: the
instruments work where the camera looks without following its wobble): on the image ray at the instrument's own
azimuth (the side its port is on, turned by a slow wander, kept at least 80 deg from the others' so that the
instruments work side by side), at a radius set by its "reach", ``touch`` above the tissue (a slow signal
clipped at 0: for part of the time the instrument comes down onto the surface, its lowest point within
~0.3 mm). Reach 0 holds the tip near its entry border, 1 nearer the image centre (past it for one instrument);
from 1 to 2 the tip comes nearer the lens along its pixel ray (up to 60 % of the way, never nearer than
``cfg.instrument_nearest``, 35 %, of the camera's distance to the tissue; 0.2 comes 75 % of the way) and back
out, which is how large coverage is made. Then, in this order:
the tip is lifted until the instrument's lowest surface sample clears the tissue by ``touch``; two instruments
nearer than 1 mm (``instrument_gap``, exact signed distances) are both retracted along their shafts; the tip
moves towards that aim by at most ``cfg.instrument_speed`` (25 mm/s); the result is lifted out of the tissue and
separated from the other instruments again (which can add a little speed). The reach of each instrument follows
the view share of the instruments (a 96 px wide render of them alone, every frame) to
``cfg.instrument_coverage`` (default 0.05 + 0.025 N: N = 2 -> 10 %), varied by +-25 % over time.

Measured over 90 flights of 150 frames (N = 1, 2, 3; default coverage and 0.3; every motion; seeds 0-2;
2026-12-24): the view share averages 7.5 / 9.9 / 12.2 % for N = 1 / 2 / 3 (single frames 5.2-17.3 %); a target
of 0.3 gives 17 / 20 / 22 % (frames up to 33 %), the instruments near the lens: collision-free instruments cannot
cover much more. The tips' largest speed was 25 mm/s (29.3 in one flight), a jaw end's 32 mm/s; no dense
surface sample of an instrument was inside the tissue or inside another instrument; at the default coverage
the instruments were down on the tissue in 10-62 % of the frames.

Ground truth of a frame (``lapnav.frames.StereoFrame``): ``gt_depth`` is what the camera sees (instrument depth
where an instrument is in front), ``tissue_depth`` the tissue alone, ``gt_instrument_mask`` (and
``gt_instrument_mask_right``) the exact instrument pixels of the rectified left (right) view, i.e. exactly
``gt_depth < tissue_depth`` or instrument over no tissue. ``gt_points`` (the reconstruction's ground truth)
stays the tissue only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import StereoCamera
from .config import SimConfig

# ----------------------------------------------------------------------------------------------- materials
AMBIENT = 0.12  # as the tissue's (lapnav.sim.render)
FALL_MAX = 2.5  # the inverse-square fall-off stops growing at 0.63 x the exposure distance (the light guide is a
# ring around the lens, not a point: an instrument right in front of the lens is not lit without bound)


@dataclass(frozen=True)
class Material:
    albedo: tuple  # linear RGB diffuse reflectance
    specular: float  # peak Blinn-Phong reflectance
    shininess: float  # Blinn-Phong exponent


PLASTIC = Material((0.012, 0.012, 0.014), 0.06, 16.0)  # black shaft: weak, broad highlight
METAL = Material((0.07, 0.07, 0.075), 1.5, 40.0)  # stainless steel: strong highlight
BRUSHED = Material((0.09, 0.09, 0.095), 0.25, 12.0)  # the jaws' flat, serrated faces: a broad, duller highlight
MATERIALS = (PLASTIC, METAL, BRUSHED)

# ------------------------------------------------------------------------------------------------ geometry
SHAFT_RADIUS = (0.0025, 0.0040)  # m: 5-8 mm shafts
PORT_DISTANCE = (0.090, 0.120)  # m: lateral distance of a port from where the flight looks
PORT_HEIGHT = (0.060, 0.090)  # m: height of a port above the tissue
PORT_AZIMUTH = (0.0, np.pi, 0.5 * np.pi)  # rad in the first view's image plane: right, left, bottom
REACH = (0.85, (-0.3, 0.15, 0.35), (0.1, 0.35, 0.5))  # tip position along its azimuth (half-image units) at reach 0, at
# reach 1 for 1, 2, 3 instruments (nearer the centre for fewer), at reach 2
MIN_AZIMUTH_GAP = np.deg2rad(80)  # least angle between two instruments' tips about the image centre
LIFT_MARGIN = 0.05  # at reach 2 a tip comes nearer the camera by 1 - cfg.instrument_nearest - this share of its
# distance (0.6 at the default 0.35), so that the least depth (cfg.instrument_nearest) is what bounds it
SEPARATION = 0.001  # m: least gap between two instruments (``instrument_gap``)
GAIN = 0.15  # reach change per frame per relative coverage error
SMOOTH_S = 0.7  # s: the smoothing of the camera path the instruments aim from
UP = np.array([0.0, 0.0, -1.0])  # away from the tissue (world z points into it)


@dataclass(frozen=True)
class Cylinder:
    p0: np.ndarray  # (3,) start of the axis
    axis: np.ndarray  # (3,) unit
    length: float
    radius: float
    material: int  # index into MATERIALS


@dataclass(frozen=True)
class Box:
    center: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) unit axes as columns
    half: np.ndarray  # (3,) half sizes along the axes
    material: int


@dataclass(frozen=True)
class InstrumentModel:
    """One instrument's fixed parameters (metres, radians)."""

    port: np.ndarray  # (3,) world
    radius: float  # shaft
    shaft_material: int
    wrist_length: float
    wrist_radius: float
    jaw_length: float
    jaw_width: float
    jaw_thickness: float  # of one jaw (the closed pair is twice as thick)
    jaw_max: float  # largest opening angle between the jaws


def shaft_frame(model: InstrumentModel, tip: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, e1, e2): the shaft direction (port -> tip) and the rolled perpendicular axes (jaws open along e1)."""
    a = np.asarray(tip, float) - model.port
    a = a / np.linalg.norm(a)
    ref = np.cross(a, [0.0, 0.0, 1.0])
    if np.linalg.norm(ref) < 1e-6:
        ref = np.cross(a, [1.0, 0.0, 0.0])
    e1 = ref / np.linalg.norm(ref)
    e2 = np.cross(a, e1)
    c, s = np.cos(roll), np.sin(roll)
    e1, e2 = c * e1 + s * e2, -s * e1 + c * e2
    return a, e1, e2


def instrument_parts(model: InstrumentModel, tip: np.ndarray, roll: float, jaw: float) -> list:
    """The parts (world) of one instrument whose jaw hinge is at ``tip``: shaft, wrist, two jaws."""
    tip = np.asarray(tip, float)
    a, e1, e2 = shaft_frame(model, tip, roll)
    insertion = float(np.linalg.norm(tip - model.port))
    w0 = tip - model.wrist_length * a
    parts = [
        Cylinder(model.port.copy(), a, insertion - model.wrist_length, model.radius, model.shaft_material),
        Cylinder(w0, a, model.wrist_length, model.wrist_radius, 1),
    ]
    c, s = np.cos(0.5 * jaw), np.sin(0.5 * jaw)
    L, t, w = model.jaw_length, model.jaw_thickness, model.jaw_width
    for j in (1.0, -1.0):
        d = c * a + j * s * e1  # along the jaw
        n = -s * a + j * c * e1  # away from the other jaw
        center = tip + 0.5 * L * d + 0.5 * t * n
        parts.append(Box(center, np.stack([d, n, e2], 1), np.array([0.5 * L, 0.5 * t, 0.5 * w]), 2))
    return parts


def signed_distance(parts: list, P: np.ndarray) -> np.ndarray:
    """(M,) exact signed distance (m, negative inside) of points P (M, 3) to the union of ``parts`` (world)."""
    P = np.asarray(P, float).reshape(-1, 3)
    out = np.full(len(P), np.inf)
    for p in parts:
        if isinstance(p, Box):
            q = np.abs((P - p.center) @ p.axes) - p.half
        else:  # capped cylinder: radial and axial excess
            rel = P - p.p0
            s = rel @ p.axis
            r = np.linalg.norm(rel - s[:, None] * p.axis, axis=1)
            q = np.stack([r - p.radius, np.abs(s - 0.5 * p.length) - 0.5 * p.length], 1)
        d = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        out = np.minimum(out, d)
    return out


def instrument_gap(a: list, b: list) -> float:
    """Least distance (m) between the surfaces of two instruments' parts (negative: they intersect), measured
    at the surface samples of each (``surface_points``) against the other's exact signed distance."""
    return float(min(signed_distance(b, surface_points(a)).min(), signed_distance(a, surface_points(b)).min()))


def jaw_tips(model: InstrumentModel, tip: np.ndarray, roll: float, jaw: float) -> np.ndarray:
    """(2, 3) world points at the far end of each jaw (the fastest points of an instrument)."""
    a, e1, _ = shaft_frame(model, tip, roll)
    c, s = np.cos(0.5 * jaw), np.sin(0.5 * jaw)
    return np.stack([np.asarray(tip, float) + model.jaw_length * (c * a + j * s * e1) for j in (1.0, -1.0)])


def surface_points(parts: list, dense: bool = False) -> np.ndarray:
    """(M, 3) world points on the surfaces of ``parts`` (for tissue clearance): box lattices, cylinder rings; the
    shaft is sampled densely near its tip, where it can come near the tissue. ``dense``: finer (tests)."""
    out = []
    nr = 24 if dense else 12
    ang = np.linspace(0, 2 * np.pi, nr, endpoint=False)
    for p in parts:
        if isinstance(p, Box):
            nl, nw = (9, 5) if dense else (5, 3)
            g = np.stack(
                np.meshgrid(np.linspace(-1, 1, nl), np.linspace(-1, 1, nw), np.linspace(-1, 1, nw), indexing="ij"), -1
            ).reshape(-1, 3)
            g = g[np.abs(g).max(1) == 1]  # on the faces
            out.append(p.center + (g * p.half) @ p.axes.T)
        else:
            u = np.cross(p.axis, [0.0, 0.0, 1.0])
            if np.linalg.norm(u) < 1e-6:
                u = np.cross(p.axis, [1.0, 0.0, 0.0])
            u = u / np.linalg.norm(u)
            v = np.cross(p.axis, u)
            ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
            if p.length <= 0.02:  # the wrist: both ends and between
                s = np.linspace(0, p.length, 5 if dense else 3)
            else:  # the shaft: from its tip end (p0 + length) backwards, denser near the tip
                back = np.concatenate([np.arange(0, 0.02, 0.001 if dense else 0.002), np.geomspace(0.02, 0.2, 12)])
                s = p.length - back[back <= p.length]
            pts = p.p0 + s[:, None, None] * p.axis + p.radius * ring[None]
            out.append(pts.reshape(-1, 3))
            if dense:  # the caps' discs
                for sc in (0.0, p.length):
                    rr = np.linspace(0, p.radius, 4)[:, None, None]
                    out.append((p.p0 + sc * p.axis + rr * ring[None]).reshape(-1, 3))
    return np.concatenate(out)


# ------------------------------------------------------------------------------------------------ ray casting
def _camera_parts(parts: list, T_world_cam: np.ndarray) -> list:
    T = np.asarray(T_world_cam, float)
    R, t = T[:3, :3], T[:3, 3]
    out = []
    for p in parts:
        if isinstance(p, Box):
            out.append(Box((p.center - t) @ R, R.T @ p.axes, p.half, p.material))
        else:
            out.append(Cylinder((p.p0 - t) @ R, p.axis @ R, p.length, p.radius, p.material))
    return out


def intersect_cylinder(c: Cylinder, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays from the origin along D (N, 3) (camera frame, z = 1: t is the depth) with a finite
    capped cylinder: (t (N,), inf where none; outward unit normal (N, 3))."""
    a = c.axis
    m = -c.p0  # ray origin relative to p0
    ma = float(m @ a)
    mp = m - ma * a
    da = D @ a
    dp = D - da[:, None] * a
    A = np.einsum("ij,ij->i", dp, dp)
    B = 2.0 * (dp @ mp)
    C = float(mp @ mp) - c.radius**2
    disc = B * B - 4 * A * C
    t = np.full(len(D), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-B - np.sqrt(disc)) / (2 * A)
        s = ma + ts * da
        side = (disc >= 0) & (A > 1e-18) & (ts > 0) & (s >= 0) & (s <= c.length)
        t = np.where(side, ts, t)
        which = np.where(side, 0, -1)
        for k, sc in ((1, 0.0), (2, c.length)):
            tc = (sc - ma) / da
            r = mp + tc[:, None] * dp
            cap = (np.abs(da) > 1e-18) & (tc > 0) & (np.einsum("ij,ij->i", r, r) <= c.radius**2) & (tc < t)
            t = np.where(cap, tc, t)
            which = np.where(cap, k, which)
    n = np.zeros_like(D)
    hit = which == 0
    if hit.any():
        n[hit] = (mp + t[hit, None] * dp[hit]) / c.radius
    n[which == 1] = -a
    n[which == 2] = a
    return t, n


def intersect_box(b: Box, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays from the origin along D (N, 3) with an oriented box (slabs): (t, inf none; normal)."""
    o = -b.center @ b.axes  # origin in box coordinates
    d = D @ b.axes
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-b.half - o) / d
        t2 = (b.half - o) / d
    lo = np.minimum(t1, t2)
    hi = np.maximum(t1, t2)
    k = np.argmax(lo, axis=1)
    tn = lo[np.arange(len(D)), k]
    tf = hi.min(axis=1)
    hit = (tn <= tf) & (tn > 0) & np.isfinite(tn)
    t = np.where(hit, tn, np.inf)
    sign = -np.sign(d[np.arange(len(D)), k])
    n = b.axes.T[k] * sign[:, None]
    return t, n


def _bbox(p, K: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (u0, u1, v0, v1), inclusive, that holds the image of a part (camera frame), or None.
    Bounds: a capsule (two end spheres) around a cylinder's axis clipped to z >= radius + 1 mm; a box's sphere."""
    if isinstance(p, Box):
        spheres = [(p.center, float(np.linalg.norm(p.half)))]
    else:
        a, b = p.p0, p.p0 + p.length * p.axis
        r = p.radius
        zc = r + 1e-3
        if a[2] < zc and b[2] < zc:
            return None
        if a[2] < zc:
            a = a + (b - a) * (zc - a[2]) / (b[2] - a[2])
        elif b[2] < zc:
            b = b + (a - b) * (zc - b[2]) / (a[2] - b[2])
        spheres = [(a, r), (b, r)]
    us, vs = [], []
    for c, r in spheres:
        if c[2] - r <= 1e-4:
            return 0, width - 1, 0, height - 1
        for x in (c[0] - r, c[0] + r):
            for z in (c[2] - r, c[2] + r):
                us.append(K[0, 0] * x / z + K[0, 2])
        for y in (c[1] - r, c[1] + r):
            for z in (c[2] - r, c[2] + r):
                vs.append(K[1, 1] * y / z + K[1, 2])
    u0, u1 = max(int(np.floor(min(us))), 0), min(int(np.ceil(max(us))), width - 1)
    v0, v1 = max(int(np.floor(min(vs))), 0), min(int(np.ceil(max(vs))), height - 1)
    if u0 > u1 or v0 > v1:
        return None
    return u0, u1, v0, v1


@dataclass
class InstrumentView:
    """What one camera sees of the instruments alone."""

    depth: np.ndarray  # (H, W) float64 m (camera z), inf where no instrument
    normal: np.ndarray  # (H, W, 3) float64 camera frame
    material: np.ndarray  # (H, W) int8, -1 none
    instrument: np.ndarray  # (H, W) int8: which instrument, -1 none


def cast_instruments(
    instruments: list[list], K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int, full: bool = False
) -> InstrumentView:
    """Exact ray cast of the parts of every instrument (``instruments``: one list of parts each, world) at every
    pixel centre of a camera. ``full``: every pixel is cast (no bounding rectangles; the tests' reference)."""
    K = np.asarray(K, float)
    depth = np.full((height, width), np.inf)
    normal = np.zeros((height, width, 3))
    material = np.full((height, width), -1, np.int8)
    which = np.full((height, width), -1, np.int8)
    for k, parts in enumerate(instruments):
        for p in _camera_parts(parts, T_world_cam):
            box = (0, width - 1, 0, height - 1) if full else _bbox(p, K, width, height)
            if box is None:
                continue
            u0, u1, v0, v1 = box
            v, u = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
            D = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1).reshape(-1, 3)
            t, n = intersect_box(p, D) if isinstance(p, Box) else intersect_cylinder(p, D)
            t = t.reshape(u.shape)
            sub = depth[v0 : v1 + 1, u0 : u1 + 1]
            near = t < sub
            if not near.any():
                continue
            sub[near] = t[near]
            normal[v0 : v1 + 1, u0 : u1 + 1][near] = n.reshape(*u.shape, 3)[near]
            material[v0 : v1 + 1, u0 : u1 + 1][near] = p.material
            which[v0 : v1 + 1, u0 : u1 + 1][near] = k
    return InstrumentView(depth, normal, material, which)


def shade_instruments(view: InstrumentView, K: np.ndarray, light_cam: np.ndarray, light_ref: float | None):
    """Linear RGB radiance (H, W, 3) float32 of the instrument pixels (0 elsewhere): Blinn-Phong, light at
    ``light_cam`` (camera frame), eye at the camera centre, (light_ref / distance)^2 fall-off when given (at most
    FALL_MAX)."""
    H, W = view.depth.shape
    out = np.zeros((H, W, 3), np.float32)
    hit = np.isfinite(view.depth)
    if not hit.any():
        return out
    vv, uu = np.nonzero(hit)
    z = view.depth[hit]
    X = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1)
    n = view.normal[hit]
    L = np.asarray(light_cam, float) - X
    d2 = np.einsum("ij,ij->i", L, L)
    L /= np.sqrt(d2)[:, None]
    V = -X / np.linalg.norm(X, axis=1)[:, None]
    Hv = L + V
    Hv /= np.linalg.norm(Hv, axis=1)[:, None]
    ndl = np.maximum(np.einsum("ij,ij->i", n, L), 0)
    ndh = np.maximum(np.einsum("ij,ij->i", n, Hv), 0)
    mat = view.material[hit]
    alb = np.array([MATERIALS[m].albedo for m in range(len(MATERIALS))])[mat]
    ks = np.array([m.specular for m in MATERIALS])[mat]
    sh = np.array([m.shininess for m in MATERIALS])[mat]
    fall = np.minimum(light_ref**2 / np.maximum(d2, 1e-12), FALL_MAX) if light_ref is not None else 1.0
    rgb = alb * ((AMBIENT + (1 - AMBIENT) * ndl) * fall)[:, None] + (ks * ndh**sh * (ndl > 0) * fall)[:, None]
    out[hit] = rgb.astype(np.float32)
    return out


def composite(lin: np.ndarray, tissue_depth: np.ndarray, view: InstrumentView, rgb: np.ndarray):
    """(radiance, depth the camera sees (float32), instrument mask): the instruments over the tissue, z-buffered.
    The mask is exactly float32(instrument depth) < tissue depth, or an instrument where no tissue is seen."""
    inst = view.depth.astype(np.float32)
    mask = (inst < tissue_depth) | (np.isnan(tissue_depth) & np.isfinite(inst))
    out = np.where(mask[..., None], rgb, lin).astype(np.float32)
    depth = np.where(mask, inst, tissue_depth).astype(np.float32)
    return out, depth, mask


# ------------------------------------------------------------------------------------------------ surfaces
class HeightSurface:
    """Clearance above the procedural tissue: h(x, y) - z (m, vertical), NaN off the grid."""

    def __init__(self, scene):
        self.scene = scene

    def clearance(self, P: np.ndarray) -> np.ndarray:
        P = np.asarray(P, float).reshape(-1, 3)
        h, _, _ = self.scene.sample_height(P[:, 0], P[:, 1])
        return h - P[:, 2]


class KeyframeSurface:
    """Clearance in front of a keyframe mesh (lapnav.sim.keyframe): surface depth minus point depth along the
    keyframe camera's ray (the keyframe camera looks along world +z); NaN where the keyframe has no depth."""

    def __init__(self, scene, cfg: SimConfig):
        hk, wk = scene.disparity.shape
        self.f = cfg.focal_1280 * hk / 1024.0
        fb = self.f * cfg.baseline * cfg.scene_scale
        with np.errstate(divide="ignore", invalid="ignore"):
            self.z = np.where(scene.disparity > 0, fb / scene.disparity, np.nan)
        self.c = ((wk - 1) / 2.0, (hk - 1) / 2.0)
        self.t = np.asarray(scene.T_world_kf, float)[:3, 3]

    def clearance(self, P: np.ndarray) -> np.ndarray:
        X = np.asarray(P, float).reshape(-1, 3) - self.t
        hk, wk = self.z.shape
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.f * X[:, 0] / X[:, 2] + self.c[0]
            v = self.f * X[:, 1] / X[:, 2] + self.c[1]
        ok = (X[:, 2] > 0) & (u >= 0) & (u <= wk - 1) & (v >= 0) & (v <= hk - 1)
        out = np.full(len(X), np.nan)
        u, v = u[ok], v[ok]
        i = np.minimum(np.floor(u).astype(int), wk - 2)
        j = np.minimum(np.floor(v).astype(int), hk - 2)
        fx, fy = u - i, v - j
        z = self.z
        zs = (z[j, i] * (1 - fx) + z[j, i + 1] * fx) * (1 - fy) + (z[j + 1, i] * (1 - fx) + z[j + 1, i + 1] * fx) * fy
        out[ok] = zs - X[ok, 2]
        return out


def surface_of(scene, cfg: SimConfig):
    return KeyframeSurface(scene, cfg) if cfg.scene_from else HeightSurface(scene)


def ray_hit(surface, origin: np.ndarray, direction: np.ndarray, t_max: float = 0.3) -> float:
    """Distance along ``direction`` (unit) from ``origin`` to the first point of the surface (NaN if none)."""
    ts = np.arange(0.002, t_max, 0.001)
    c = surface.clearance(origin + ts[:, None] * direction)
    below = np.nonzero(c <= 0)[0]
    if len(below) == 0:
        return float("nan")
    k = below[0]
    if k == 0:
        return float(ts[0])
    lo, hi = ts[k - 1], ts[k]
    for _ in range(40):
        m = 0.5 * (lo + hi)
        cm = surface.clearance(origin + m * direction)[0]
        if cm > 0 or np.isnan(cm):
            lo = m
        else:
            hi = m
    return float(hi)


# ------------------------------------------------------------------------------------------------ motion
def _signal(rng: np.random.Generator, t: np.ndarray, periods: tuple[float, float], k: int = 3) -> np.ndarray:
    """Sum of k random sinusoids of time ``t`` (s) with periods in ``periods`` (s); amplitude about 1."""
    out = np.zeros_like(t)
    for _ in range(k):
        out += rng.uniform(0.5, 1.0) * np.sin(2 * np.pi * t / rng.uniform(*periods) + rng.uniform(0, 2 * np.pi))
    return out / np.sqrt(0.5 * k * 0.6)


def _smooth_poses(poses: np.ndarray, sigma: float) -> np.ndarray:
    """Poses low-passed (Gaussian over frames, ``sigma`` frames): positions, and rotations re-orthonormalised."""
    from scipy.ndimage import gaussian_filter1d

    out = np.array(poses, float, copy=True)
    if sigma <= 0 or len(poses) < 2:
        return out
    out[:, :3, 3] = gaussian_filter1d(out[:, :3, 3], sigma, axis=0, mode="nearest")
    Rs = gaussian_filter1d(out[:, :3, :3], sigma, axis=0, mode="nearest")
    U, _, Vt = np.linalg.svd(Rs)
    out[:, :3, :3] = U @ Vt
    return out


def default_coverage(n: int) -> float:
    """The share of the view N instruments aim at when ``cfg.instrument_coverage`` is 0: 0.05 + 0.025 N."""
    return 0.05 + 0.025 * n if n > 0 else 0.0


@dataclass
class InstrumentPlan:
    """The instruments of a flight: their models and per-frame state (the tip is the jaw hinge, world)."""

    models: list[InstrumentModel]
    tips: np.ndarray  # (frames, N, 3) m, world
    roll: np.ndarray  # (frames, N) rad
    jaw: np.ndarray  # (frames, N) rad: opening angle between the jaws
    touch: np.ndarray  # (frames, N) m: the clearance each frame aimed at for the lowest point (0 = touching)
    target: np.ndarray  # (frames,) the view share aimed at
    coverage: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (frames,) coarse estimate (union)

    def parts(self, i: int) -> list[list]:
        """The parts of every instrument at frame ``i`` (one list per instrument, world)."""
        return [
            instrument_parts(m, self.tips[i, k], self.roll[i, k], self.jaw[i, k]) for k, m in enumerate(self.models)
        ]

    def jaw_tips(self, i: int) -> np.ndarray:
        """(N, 2, 3) the jaw ends at frame ``i``."""
        return np.stack(
            [jaw_tips(m, self.tips[i, k], self.roll[i, k], self.jaw[i, k]) for k, m in enumerate(self.models)]
        )


class _Planner:
    COARSE_W = 96  # px: width of the coverage estimate's render

    def __init__(self, cfg: SimConfig, camera: StereoCamera, poses: np.ndarray, surface):
        self.cfg, self.camera, self.poses, self.surface = cfg, camera, np.asarray(poses, float), surface
        self.n = int(cfg.instruments)
        self.frames = len(self.poses)
        self.rng = np.random.default_rng([int(cfg.seed), int(cfg.instrument_seed), 0x1257])
        s = min(1.0, self.COARSE_W / camera.width)
        self.Kc = np.array(camera.K, float)
        self.Kc[:2] *= s
        self.wc, self.hc = max(8, int(round(camera.width * s))), max(8, int(round(camera.height * s)))
        self.half = np.array([(camera.width - 1) / 2 / camera.K[0, 0], (camera.height - 1) / 2 / camera.K[1, 1]])
        self.smooth = _smooth_poses(self.poses, SMOOTH_S * cfg.fps)
        self.distance = np.array([ray_hit(surface, T[:3, 3], T[:3, 2]) for T in self.poses])  # along the axis
        self.distance = np.where(np.isfinite(self.distance), self.distance, 0.07)

    def _aim_point(self, i: int) -> np.ndarray:
        """Where the smoothed camera's optical axis meets the tissue (or 70 mm ahead)."""
        T = self.smooth[i]
        d = T[:3, 2]
        t = ray_hit(self.surface, T[:3, 3], d)
        return T[:3, 3] + (t if np.isfinite(t) else 0.07) * d

    def models(self) -> list[InstrumentModel]:
        rng = self.rng
        mid = len(self.poses) // 2
        S = self._aim_point(mid)
        Tm = self.smooth[mid]
        x, y = Tm[:3, 0].copy(), Tm[:3, 1].copy()
        x[2] = y[2] = 0.0  # image right / down, horizontal
        x /= np.linalg.norm(x)
        y = y - (y @ x) * x
        y /= np.linalg.norm(y)
        out = []
        for k in range(self.n):
            az = PORT_AZIMUTH[k] + rng.uniform(-0.25, 0.25)
            dist = rng.uniform(*PORT_DISTANCE)
            height = rng.uniform(*PORT_HEIGHT)
            while True:  # outside every view of the flight (with a margin)
                port = S + dist * (np.cos(az) * x + np.sin(az) * y) + height * UP
                if not self._port_seen(port) or dist > 0.3:
                    break
                dist += 0.01
            r = rng.uniform(*SHAFT_RADIUS)
            wr = r * rng.uniform(0.8, 0.95)
            out.append(
                InstrumentModel(
                    port=port,
                    radius=r,
                    shaft_material=int(rng.uniform() < 0.3),  # 70 % black plastic shafts
                    wrist_length=rng.uniform(0.004, 0.007),
                    wrist_radius=wr,
                    jaw_length=rng.uniform(0.007, 0.010),
                    jaw_width=1.3 * wr,
                    jaw_thickness=0.7 * wr,
                    jaw_max=np.deg2rad(rng.uniform(30, 50)),
                )
            )
        return out

    def _port_seen(self, port: np.ndarray) -> bool:
        K = self.camera.K
        P = np.einsum("nji,nj->ni", self.poses[:, :3, :3], port - self.poses[:, :3, 3])
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2]
            v = K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]
        W, H = self.camera.width, self.camera.height
        inside = (P[:, 2] > 0) & (u > -0.2 * W) & (u < 1.2 * W) & (v > -0.2 * H) & (v < 1.2 * H)
        return bool(inside.any())

    def _lowest(self, m: InstrumentModel, tip, roll, jaw) -> float:
        c = self.surface.clearance(surface_points(instrument_parts(m, tip, roll, jaw)))
        return float(np.nanmin(c)) if np.isfinite(c).any() else np.inf

    def _lift(self, m: InstrumentModel, tip, roll, jaw, clear: float) -> np.ndarray:
        """The tip raised (along UP) until the instrument's lowest point clears the tissue by ``clear``."""
        tip = np.array(tip, float)
        for _ in range(8):
            low = self._lowest(m, tip, roll, jaw)
            if low >= clear - 1e-6:
                break
            tip = tip + (clear - low + 1e-5) * UP
        return tip

    def _azimuths(self, i: int, models: list[InstrumentModel], wander: np.ndarray) -> np.ndarray:
        """(N,) image azimuths (rad, half-image units) of the instruments' tips in frame i: each the side its port
        is on, turned by its wander, and pushed apart to at least MIN_AZIMUTH_GAP from the others."""
        R, c = self.smooth[i][:3, :3], self.smooth[i][:3, 3]
        az = np.array([np.arctan2(*((R.T @ (m.port - c))[1::-1] / self.half[::-1])) for m in models]) + wander
        for _ in range(20):
            moved = False
            for a in range(len(az)):
                for b in range(a + 1, len(az)):
                    d = np.angle(np.exp(1j * (az[b] - az[a])))
                    if abs(d) < MIN_AZIMUTH_GAP:
                        push = 0.5 * (MIN_AZIMUTH_GAP - abs(d)) * (1 if d >= 0 else -1)
                        az[a] -= push
                        az[b] += push
                        moved = True
            if not moved:
                break
        return az

    def _desired(
        self, i: int, k: int, m: InstrumentModel, reach: float, azimuth: float, roll, jaw, touch
    ) -> np.ndarray:
        """The tip the instrument aims at in frame i for a reach (0: near its entry border, 1: nearer the image
        centre, up to 2: raised towards the camera) along its image ``azimuth`` (``_azimuths``)."""
        T = self.smooth[i]
        R, c = T[:3, :3], T[:3, 3]
        e = np.array([np.cos(azimuth), np.sin(azimuth)])
        end = REACH[1][self.n - 1]
        if reach <= 1.0:
            radial = REACH[0] + (end - REACH[0]) * reach
        else:  # nearer the camera, and back out so that the tips stay apart
            radial = end + (REACH[2][self.n - 1] - end) * (reach - 1.0)
        xy = radial * e * self.half  # along its own azimuth
        d = R @ np.array([xy[0], xy[1], 1.0])
        d /= np.linalg.norm(d)
        t = ray_hit(self.surface, c, d)
        if not np.isfinite(t):
            t = 0.07
        if reach <= 1.0:
            return self._lift(m, c + t * d, roll, jaw, touch)
        # beyond full reach: on the same pixel ray, nearer the camera (the tissue's clearance then larger)
        tip = self._lift(m, c + t * d, roll, jaw, touch)
        lift = 1.0 - self.cfg.instrument_nearest - LIFT_MARGIN
        return c + (tip - c) * (1.0 - lift * (reach - 1.0))

    def _not_too_near(self, i: int, tip: np.ndarray) -> np.ndarray:
        """The tip moved away from camera i along its ray, to a depth of at least cfg.instrument_nearest x the
        camera's distance to the tissue (its image position stays)."""
        T = self.poses[i]
        c, z = T[:3, 3], T[:3, 2]
        depth = float((tip - c) @ z)
        least = self.cfg.instrument_nearest * self.distance[i]
        return tip if depth >= least else c + (tip - c) * (least / max(depth, 1e-4))

    def _separate(self, models: list[InstrumentModel], tips: np.ndarray, roll, jaw, gap: float) -> np.ndarray:
        """Tips retracted (along their shafts, towards their ports) so that no two instruments come closer than
        ``gap`` (``instrument_gap``): both of a pair that would, by half the shortfall each."""
        tips = np.array(tips, float)
        for _ in range(10):
            moved = False
            for a in range(len(models)):
                for b in range(a + 1, len(models)):
                    pa = instrument_parts(models[a], tips[a], roll[a], jaw[a])
                    pb = instrument_parts(models[b], tips[b], roll[b], jaw[b])
                    need = gap - instrument_gap(pa, pb)
                    if need <= 0:
                        continue
                    for k in (a, b):
                        back = models[k].port - tips[k]
                        tips[k] = tips[k] + back / np.linalg.norm(back) * min(0.5 * need + 2e-4, 0.005)
                    moved = True
            if not moved:
                break
        return tips

    def coverage(self, i: int, instruments: list[list]) -> np.ndarray:
        """Per-instrument view share at frame i (coarse render, instruments alone)."""
        v = cast_instruments(instruments, self.Kc, self.poses[i], self.wc, self.hc)
        return np.array([(v.instrument == k).mean() for k in range(len(instruments))])

    def run(self) -> InstrumentPlan:
        cfg = self.cfg
        models = self.models()
        n, F = self.n, self.frames
        rng = self.rng
        t = np.arange(F) / cfg.fps
        total = cfg.instrument_coverage if cfg.instrument_coverage > 0 else default_coverage(n)
        target = total * (1 + 0.25 * np.clip(_signal(rng, t, (6.0, 14.0), 2), -1, 1))
        roll = np.stack([rng.uniform(-np.pi, np.pi) + 0.9 * _signal(rng, t, (5.0, 12.0)) for _ in range(n)], 1)
        jaw = np.stack(
            [
                m.jaw_max
                * np.clip(0.5 - 0.6 * np.cos(2 * np.pi * t / rng.uniform(1.5, 3.5) + rng.uniform(0, 6.3)), 0, 1)
                for m in models
            ],
            1,
        )
        touch = np.stack([np.maximum(0.0, 0.003 + 0.006 * _signal(rng, t, (3.0, 8.0))) for _ in range(n)], 1)
        wander = np.stack([0.3 * np.clip(_signal(rng, t, (5.0, 12.0)), -1.2, 1.2) for _ in range(n)], 1)
        step = cfg.instrument_speed / cfg.fps
        tips = np.zeros((F, n, 3))
        reach = np.zeros(n)
        cov = np.zeros(F)
        az0 = self._azimuths(0, models, wander[0])
        for k, m in enumerate(models):  # frame 0: the reach that gives the target (bisection)
            lo, hi = 0.0, 2.0
            for _ in range(10):
                r = 0.5 * (lo + hi)
                tip = self._desired(0, k, m, r, az0[k], roll[0, k], jaw[0, k], touch[0, k])
                c = self.coverage(0, [instrument_parts(m, tip, roll[0, k], jaw[0, k])])[0]
                lo, hi = (r, hi) if c < target[0] / n else (lo, r)
            reach[k] = 0.5 * (lo + hi)
        for i in range(F):
            az = self._azimuths(i, models, wander[i])
            want = np.stack(
                [
                    self._desired(i, k, m, reach[k], az[k], roll[i, k], jaw[i, k], touch[i, k])
                    for k, m in enumerate(models)
                ]
            )
            want = self._separate(models, want, roll[i], jaw[i], SEPARATION)
            want = np.stack([self._not_too_near(i, want[k]) for k in range(n)])
            if i > 0:  # at most cfg.instrument_speed, never into the tissue nor into another instrument
                d = want - tips[i - 1]
                dn = np.linalg.norm(d, axis=1, keepdims=True)
                want = tips[i - 1] + d * np.minimum(1.0, step / np.maximum(dn, 1e-12))
                want = np.stack([self._lift(m, want[k], roll[i, k], jaw[i, k], 0.0) for k, m in enumerate(models)])
                want = self._separate(models, want, roll[i], jaw[i], 0.0)  # the straight move may pass too near
            tips[i] = want
            parts = [instrument_parts(m, want[k], roll[i, k], jaw[i, k]) for k, m in enumerate(models)]
            share = self.coverage(i, parts)
            cov[i] = share.sum()
            each = (target[i] / n - share) / max(target[i] / n, 1e-3)
            together = (target[i] - share.sum()) / max(target[i], 1e-3)
            reach = np.clip(reach + GAIN * np.clip(0.5 * (each + together), -1, 1), 0.0, 2.0)
        return InstrumentPlan(models, tips, roll, jaw, touch, target, cov)


def plan_instruments(cfg: SimConfig, scene, camera: StereoCamera, poses: np.ndarray) -> InstrumentPlan | None:
    """The instruments of a flight (None when ``cfg.instruments`` is 0). Deterministic in (seed,
    instrument_seed, the poses, the scene)."""
    if not int(cfg.instruments):
        return None
    return _Planner(cfg, camera, poses, surface_of(scene, cfg)).run()


# ------------------------------------------------------------------------------------------------ frames
@dataclass
class InstrumentFrame:
    left: np.ndarray  # uint8 RGB
    right: np.ndarray
    depth: np.ndarray  # float32 m: what the left camera sees (instruments in front), NaN none
    tissue_depth: np.ndarray  # float32 m: the tissue alone
    mask: np.ndarray  # bool: instrument pixels of the left view
    mask_right: np.ndarray  # bool: of the right view
    depth_right: np.ndarray  # float32 m: what the right camera sees (its own z)


def render_frame(scene, camera: StereoCamera, T_world_cam: np.ndarray, cfg: SimConfig, index: int, parts: list[list]):
    """A frame of the tissue (procedural or keyframe scene) with the instruments ``parts`` (``plan.parts(i)``)."""
    from .render import finish_images, render_linear
    from .rig import right_pose
    from .scene import TissueScene

    T = np.asarray(T_world_cam, float)
    B = camera.baseline
    if not isinstance(scene, TissueScene):  # a lapnav.sim.keyframe.KeyframeScene
        from . import keyframe as kf

        lin_l, depth_l, lin_r, depth_r = kf.render_linear(scene, camera, T)
        light = T[:3, 3] + T[:3, 0] * (0.5 * B)
        ok = np.isfinite(depth_l)
        light_ref = float(np.median(depth_l[ok])) if ok.any() else 0.08
        vignetting = False
    else:
        lin_l, depth_l, lin_r, depth_r, light, light_ref = render_linear(scene, camera, T, cfg)
        vignetting = True
    K, W, H = camera.K, camera.width, camera.height
    views = []
    for Tc, lin, dt in ((T, lin_l, depth_l), (right_pose(T, B), lin_r, depth_r)):
        v = cast_instruments(parts, K, Tc, W, H)
        rgb = shade_instruments(v, K, (light - Tc[:3, 3]) @ Tc[:3, :3], light_ref)
        views.append(composite(lin, dt, v, rgb))
    (lin_l, d_l, m_l), (lin_r, d_r, m_r) = views
    left, right = finish_images(lin_l, lin_r, cfg, index, vignetting=vignetting)
    return InstrumentFrame(left, right, d_l, depth_l, m_l, m_r, d_r)


def half_occlusion(right_mask: np.ndarray, tissue_disparity: np.ndarray, left_mask: np.ndarray) -> np.ndarray:
    """The exact half-occlusion band of a rendered pair (the truth lapnav.instruments.occlusion estimates): the
    left view's tissue pixels whose match x - d (d the tissue's exact disparity, px; NaN: none) lies on an
    instrument of the right view (``right_mask``, the frame's gt_instrument_mask_right)."""
    h, w = right_mask.shape
    xr = np.rint(np.arange(w)[None, :] - np.nan_to_num(tissue_disparity)).astype(int)
    inside = (xr >= 0) & (xr < w)
    return inside & right_mask[np.arange(h)[:, None], np.clip(xr, 0, w - 1)] & ~left_mask
