"""Render -> associate -> fuse of one frame as compiled loops (numba) for the CPU.

This is the same computation as ``prediction.render`` + ``association.associate`` + ``association.fuse`` (the
paper's Algorithm 1, Eqs. 15-19; read those modules for the definitions and units), written as three passes
over pixels/surfels instead of ~40 whole-image tensor operations, which on a CPU spend most of their time
moving memory. The torch path stays the reference and the path for other devices; test_fusion_units checks
that both agree on the same inputs (up to float rounding: a gate evaluated in float64 here and in float32 by
torch can flip for a handful of pixels per frame).

Passes (the surfel store is the (capacity, 11) float32 / (capacity, 2) int64 arrays of ``SurfelMap``, one
surfel per row, shared with its tensors and updated in place):

1. ``render_index`` (z-buffer): every surfel splats to the pixel its centre projects to; per pixel the nearest
   STABLE surfel wins, an unstable one only where no stable one projects (key order: unstable flag, depth in
   micrometres, index);
2. ``integrate``: the rendered surfels' camera-frame vertex/normal maps; association of every valid pixel
   (centre candidate first, else the 8 neighbours' rendered surfels, with the relative depth and normal-angle
   gates, smallest ray distance d_a); centre matches update their surfel by the confidence-weighted average;
   surfels reached only through neighbours average all such measurements of the frame; unmatched pixels are
   appended as new surfels; a rendered surfel in front of a pixel's measurement by more than the depth gate
   (free space seen through it) loses that measurement's confidence; the model's vertex/normal maps at this
   pose (the next frame's prediction) are written on the way;
3. ``downsample`` (prediction pyramid) and ``remove_unstable`` (in-place compaction).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_INT64_MAX = np.iinfo(np.int64).max


@numba.njit(cache=True, nogil=True)
def render_index(f, n, R, t, fx, fy, cx, cy, h, w, min_depth, confidence_stable, start=0):
    """(h*w,) int64 surfel index per pixel (-1 = none) of the surfels ``start..n-1`` in ``f`` (cap, 11) (the
    working set of the active window: ``start`` = ``SurfelMap.active_start``)."""
    key = np.full(h * w, _INT64_MAX, dtype=np.int64)
    for j in range(start, n):
        x, y, z0 = f[j, 0], f[j, 1], f[j, 2]
        z = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z0 + t[2]
        if not (z > min_depth and z < 500.0):
            continue
        px = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z0 + t[0]
        py = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z0 + t[1]
        iz = 1.0 / z
        uf = px * iz * fx + cx + 0.5  # nearest pixel = floor(x + 0.5), inside iff 0 <= x + 0.5 < w
        vf = py * iz * fy + cy + 0.5
        if not (uf >= 0 and uf < w and vf >= 0 and vf < h):
            continue
        unstable = 1 if f[j, 10] < confidence_stable else 0
        k = ((unstable << 29) + int(z * 1e6)) * (1 << 32) + j
        p = int(vf) * w + int(uf)
        if k < key[p]:
            key[p] = k
    out = np.empty(h * w, dtype=np.int64)
    for p in range(h * w):
        out[p] = -1 if key[p] == _INT64_MAX else key[p] & 0xFFFFFFFF
    return out


@numba.njit(cache=True, nogil=True)
def render_rows(f, fi, rows, R, t, fx, fy, cx, cy, h, w, min_depth, max_depth):
    """(h*w,) int64: per pixel the nearest of the surfels ``rows`` (live ones: ``fi[j, 1] >= 0``) projecting
    there within [min_depth, max_depth] (-1 = none); the z-buffer of ``render_index`` without the stable-first
    order (the archive holds stable surfels only)."""
    key = np.full(h * w, _INT64_MAX, dtype=np.int64)
    for i in range(rows.shape[0]):
        j = rows[i]
        if fi[j, 1] < 0:
            continue
        x, y, z0 = f[j, 0], f[j, 1], f[j, 2]
        z = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z0 + t[2]
        if not (z > min_depth and z < max_depth):
            continue
        px = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z0 + t[0]
        py = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z0 + t[1]
        iz = 1.0 / z
        uf = px * iz * fx + cx + 0.5
        vf = py * iz * fy + cy + 0.5
        if not (uf >= 0 and uf < w and vf >= 0 and vf < h):
            continue
        k = int(z * 1e6) * (1 << 32) + j
        p = int(vf) * w + int(uf)
        if k < key[p]:
            key[p] = k
    out = np.empty(h * w, dtype=np.int64)
    for p in range(h * w):
        out[p] = -1 if key[p] == _INT64_MAX else key[p] & 0xFFFFFFFF
    return out


@numba.njit(cache=True, nogil=True)
def revisit_candidates(f, arch, active, valid, vertex, normal, R, t, gamma_depth, cos_max):
    """The revisit check of the active window, per pixel: where the inactive render ``arch`` (h*w,) shows a
    surfel, the active render ``active`` (h*w,) none and the frame a valid measurement (``valid`` (h,w), camera-
    frame ``vertex``/``normal`` (3,h,w)), does that surfel agree with it (camera-frame depth within
    ``gamma_depth`` x z, normal angle cosine above ``cos_max``; ``R``, ``t``: map -> camera)? Returns (pixels
    (K,) int64 of the candidates, agree (K,) bool)."""
    h, w = valid.shape
    n = 0
    for p in range(h * w):
        if arch[p] >= 0 and active[p] < 0 and valid[p // w, p % w]:
            n += 1
    pix = np.empty(n, dtype=np.int64)
    agree = np.zeros(n, dtype=np.bool_)
    k = 0
    for p in range(h * w):
        j = arch[p]
        if j < 0 or active[p] >= 0:
            continue
        v, u = p // w, p % w
        if not valid[v, u]:
            continue
        pix[k] = p
        x, y, z0 = f[j, 0], f[j, 1], f[j, 2]
        zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z0 + t[2]
        z = vertex[2, v, u]
        if abs(zc - z) < gamma_depth * z:
            d = 0.0
            for r in range(3):
                d += (R[r, 0] * f[j, 3] + R[r, 1] * f[j, 4] + R[r, 2] * f[j, 5]) * normal[r, v, u]
            agree[k] = d > cos_max
        k += 1
    return pix, agree


@numba.njit(cache=True, nogil=True)
def _lerp_update(f, j, m, c_new):
    """Surfel j <- confidence-weighted average with measurement m (11,) of confidence c_new; normal re-normalised."""
    c_old = f[j, 10]
    tot = c_old + c_new
    a = c_new / tot
    for r in range(10):
        f[j, r] = f[j, r] + a * (m[r] - f[j, r])
    f[j, 10] = tot
    nn = f[j, 3] * f[j, 3] + f[j, 4] * f[j, 4] + f[j, 5] * f[j, 5]
    s = 1.0 / math.sqrt(max(nn, 1e-24))
    f[j, 3] *= s
    f[j, 4] *= s
    f[j, 5] *= s


@numba.njit(cache=True, nogil=True)
def integrate(
    f,
    fi,
    n,
    index,
    vertex,
    normal,
    valid,
    radius,
    conf,
    colors,
    R_mc,
    t_mc,
    gamma_depth,
    cos_max,
    frame,
    out_vertex,
    out_normal,
    free_space,
):
    """Associate the frame's per-pixel surfels with the rendered model ``index`` (h*w,), fuse, append.

    f (cap, 11) float32 / fi (cap, 2) int64: the surfel store with ``n`` live surfels and room for h*w more;
    vertex, normal (3,h,w) camera frame; valid (h,w) bool; radius, conf (h,w); colors (3,h,w) 0..255;
    R_mc, t_mc: camera -> map. Writes the model's camera-frame vertex/normal maps after fusion into
    out_vertex/out_normal (3,h,w). ``free_space``: a rendered surfel in front of a valid pixel's measurement by
    more than the depth gate (z_model < (1 - gamma_depth) z) loses the measurement's confidence (clamped at 0),
    after the fusion updates. Returns the new number of surfels."""
    h, w = valid.shape
    R = R_mc
    t = t_mc
    # the model's camera-frame vertex/normal maps (map -> camera: R^T (x - t)), 0 where nothing renders; they
    # are read unchanged by the association below and overwritten where fusion changes the model
    for v in range(h):
        for u in range(w):
            j = index[v * w + u]
            if j < 0:
                for r in range(3):
                    out_vertex[r, v, u] = 0.0
                    out_normal[r, v, u] = 0.0
                continue
            dx, dy, dz = f[j, 0] - t[0], f[j, 1] - t[1], f[j, 2] - t[2]
            for r in range(3):
                out_vertex[r, v, u] = R[0, r] * dx + R[1, r] * dy + R[2, r] * dz
                out_normal[r, v, u] = R[0, r] * f[j, 3] + R[1, r] * f[j, 4] + R[2, r] * f[j, 5]
    qv, qn = out_vertex, out_normal
    # --- association: the centre candidate, else the smallest-d_a qualifying neighbour (match = surfel) ---
    centre = np.zeros(h * w, dtype=np.bool_)
    match = np.full(h * w, -1, dtype=np.int64)
    violated = np.zeros(h * w, dtype=np.bool_)
    for v in range(h):
        for u in range(w):
            if not valid[v, u]:
                continue
            x, y, z = vertex[0, v, u], vertex[1, v, u], vertex[2, v, u]
            a0, a1, a2 = normal[0, v, u], normal[1, v, u], normal[2, v, u]
            zlim = gamma_depth * z
            p = v * w + u
            j = index[p]
            if (
                j >= 0
                and abs(z - qv[2, v, u]) < zlim
                and a0 * qn[0, v, u] + a1 * qn[1, v, u] + a2 * qn[2, v, u] > cos_max
            ):
                centre[p] = True
                match[p] = j
                continue
            if free_space and j >= 0 and qv[2, v, u] > 0 and qv[2, v, u] < z - zlim:
                violated[p] = True
            ax, ay = x / z, y / z
            best = np.inf
            bj = -1
            for dv in range(-1, 2):
                vv = v + dv
                if vv < 0 or vv >= h:
                    continue
                for du in range(-1, 2):
                    uu = u + du
                    if (dv == 0 and du == 0) or uu < 0 or uu >= w:
                        continue
                    qz = qv[2, vv, uu]
                    if not (qz > 0 and abs(z - qz) < zlim):
                        continue
                    if not a0 * qn[0, vv, uu] + a1 * qn[1, vv, uu] + a2 * qn[2, vv, uu] > cos_max:
                        continue
                    qx, qy = qv[0, vv, uu], qv[1, vv, uu]
                    ex, ey, ez = qy - qz * ay, qz * ax - qx, qx * ay - qy * ax
                    da2 = ex * ex + ey * ey + ez * ez
                    if da2 < best:
                        best = da2
                        bj = index[vv * w + uu]
            match[p] = bj
    # --- centre matches (one-to-one: a surfel renders to one pixel): Eqs. 16-19 written out in float32 scalars
    # (the measurement is transformed to the map frame on the fly), stamp, re-render the pixel ---
    R00, R01, R02 = np.float32(R[0, 0]), np.float32(R[0, 1]), np.float32(R[0, 2])
    R10, R11, R12 = np.float32(R[1, 0]), np.float32(R[1, 1]), np.float32(R[1, 2])
    R20, R21, R22 = np.float32(R[2, 0]), np.float32(R[2, 1]), np.float32(R[2, 2])
    t0, t1, t2 = np.float32(t[0]), np.float32(t[1]), np.float32(t[2])
    one = np.float32(1.0)
    for v in range(h):
        for u in range(w):
            p = v * w + u
            if not centre[p]:
                continue
            j = match[p]
            x, y, z = vertex[0, v, u], vertex[1, v, u], vertex[2, v, u]
            nx, ny, nz = normal[0, v, u], normal[1, v, u], normal[2, v, u]
            c_new = conf[v, u]
            tot = f[j, 10] + c_new
            al = c_new / tot
            be = one - al
            X = be * f[j, 0] + al * (R00 * x + R01 * y + R02 * z + t0)
            Y = be * f[j, 1] + al * (R10 * x + R11 * y + R12 * z + t1)
            Z = be * f[j, 2] + al * (R20 * x + R21 * y + R22 * z + t2)
            NX = be * f[j, 3] + al * (R00 * nx + R01 * ny + R02 * nz)
            NY = be * f[j, 4] + al * (R10 * nx + R11 * ny + R12 * nz)
            NZ = be * f[j, 5] + al * (R20 * nx + R21 * ny + R22 * nz)
            s_ = one / np.sqrt(max(NX * NX + NY * NY + NZ * NZ, np.float32(1e-24)))
            NX *= s_
            NY *= s_
            NZ *= s_
            f[j, 0], f[j, 1], f[j, 2] = X, Y, Z
            f[j, 3], f[j, 4], f[j, 5] = NX, NY, NZ
            f[j, 6] = be * f[j, 6] + al * colors[0, v, u]
            f[j, 7] = be * f[j, 7] + al * colors[1, v, u]
            f[j, 8] = be * f[j, 8] + al * colors[2, v, u]
            f[j, 9] = be * f[j, 9] + al * radius[v, u]
            f[j, 10] = tot
            fi[j, 0] = frame
            dx, dy, dz = X - t0, Y - t1, Z - t2
            out_vertex[0, v, u] = R00 * dx + R10 * dy + R20 * dz
            out_vertex[1, v, u] = R01 * dx + R11 * dy + R21 * dz
            out_vertex[2, v, u] = R02 * dx + R12 * dy + R22 * dz
            out_normal[0, v, u] = R00 * NX + R10 * NY + R20 * NZ
            out_normal[1, v, u] = R01 * NX + R11 * NY + R21 * NZ
            out_normal[2, v, u] = R02 * NX + R12 * NY + R22 * NZ
    m = np.empty(11, dtype=np.float32)
    # neighbour matches of surfels without a centre match this frame: one average of all their measurements
    # (pixels grouped by surfel with a stable sort, so sums run in pixel order)
    cnt = 0
    for p in range(h * w):
        j = match[p]
        if j >= 0 and not centre[p] and fi[j, 0] != frame:
            cnt += 1
    pix = np.empty(cnt, dtype=np.int64)
    sj = np.empty(cnt, dtype=np.int64)
    cnt = 0
    for p in range(h * w):
        j = match[p]
        if j >= 0 and not centre[p] and fi[j, 0] != frame:
            pix[cnt] = p
            sj[cnt] = j
            cnt += 1
    order = np.argsort(sj, kind="mergesort")
    a = np.zeros(11, dtype=np.float64)
    i = 0
    while i < cnt:
        j = sj[order[i]]
        a[:] = 0.0
        while i < cnt and sj[order[i]] == j:
            p = pix[order[i]]
            _measurement(m, vertex, normal, radius, conf, colors, R, t, p // w, p % w)
            c = m[10]
            for r in range(10):
                a[r] += c * m[r]
            a[10] += c
            i += 1
        for r in range(10):
            m[r] = a[r] / a[10]
        _lerp_update(f, j, m, a[10])
        fi[j, 0] = frame
    # free-space violations (surfels seen in front of the measured surface): after all updates of the frame
    if free_space:
        for p in range(h * w):
            if violated[p]:
                j = index[p]
                c = f[j, 10] - conf[p // w, p % w]
                f[j, 10] = c if c > 0 else np.float32(0.0)
    # --- pass 3: unmatched valid pixels become new surfels; the prediction keeps the measurement wherever the
    # frame saw something the model did not (unmatched, or a neighbour match on a pixel with no rendered surfel)
    k = n
    for v in range(h):
        for u in range(w):
            p = v * w + u
            if not valid[v, u] or centre[p]:
                continue
            unmatched = match[p] < 0
            if unmatched:
                _measurement(m, vertex, normal, radius, conf, colors, R, t, v, u)
                for r in range(11):
                    f[k, r] = m[r]
                fi[k, 0] = frame
                fi[k, 1] = frame
                k += 1
            if unmatched or index[p] < 0:
                for r in range(3):
                    out_vertex[r, v, u] = vertex[r, v, u]
                    out_normal[r, v, u] = normal[r, v, u]
    return k


@numba.njit(cache=True, nogil=True, inline="always")
def _measurement(m, vertex, normal, radius, conf, colors, R, t, v, u):
    """The pixel's new surfel in the map frame: position, normal, colour, radius, confidence."""
    x, y, z = vertex[0, v, u], vertex[1, v, u], vertex[2, v, u]
    a, b, c = normal[0, v, u], normal[1, v, u], normal[2, v, u]
    for r in range(3):
        m[r] = R[r, 0] * x + R[r, 1] * y + R[r, 2] * z + t[r]
        m[3 + r] = R[r, 0] * a + R[r, 1] * b + R[r, 2] * c
        m[6 + r] = colors[r, v, u]
    m[9] = radius[v, u]
    m[10] = conf[v, u]


@numba.njit(cache=True, nogil=True)
def downsample(vertex, normal, out_vertex, out_normal):
    """prediction.downsample: per 2x2 block the first valid (z > 0) sample in the order (0,0) (0,1) (1,0) (1,1)."""
    h2, w2 = out_vertex.shape[1], out_vertex.shape[2]
    for v in range(h2):
        for u in range(w2):
            sv, su = 2 * v, 2 * u
            for dv, du in ((0, 0), (0, 1), (1, 0), (1, 1)):
                if vertex[2, 2 * v + dv, 2 * u + du] > 0:
                    sv, su = 2 * v + dv, 2 * u + du
                    break
            else:
                sv, su = 2 * v + 1, 2 * u + 1
            for r in range(3):
                out_vertex[r, v, u] = vertex[r, sv, su]
                out_normal[r, v, u] = normal[r, sv, su]


@numba.njit(cache=True, nogil=True)
def remove_unstable(f, fi, n, frame, confidence_stable, window):
    """Drop (in place, keeping the order) the surfels still below ``confidence_stable`` more than ``window``
    frames after creation, and those without confidence left (free-space violations); returns the new number
    of surfels."""
    k = 0
    for j in range(n):
        if (f[j, 10] < confidence_stable and frame - fi[j, 1] > window) or not f[j, 10] > 0:
            continue
        if k != j:
            f[k, :] = f[j, :]
            fi[k, :] = fi[j, :]
        k += 1
    return k


@numba.njit(cache=True, nogil=True)
def window_pass(f, fi, start, n, frame, confidence_stable, unstable_window, active_window, lo, hi):
    """``SurfelMap.window_pass`` on the rows ``start..n-1``: drop (as ``remove_unstable``) and stably partition
    into the surfels not updated for more than ``active_window`` frames (first: the new end of the archive) and
    the others; ``lo``/``hi`` (3,) get the bounding box of the first part. Returns (archived, kept in all)."""
    buf_f = np.empty((n - start, f.shape[1]), dtype=f.dtype)
    buf_i = np.empty((n - start, fi.shape[1]), dtype=fi.dtype)
    k_old = start
    k_act = 0
    for r in range(3):
        lo[r] = np.inf
        hi[r] = -np.inf
    for j in range(start, n):
        c = f[j, 10]
        if (c < confidence_stable and frame - fi[j, 1] > unstable_window) or not c > 0:
            continue
        if frame - fi[j, 0] > active_window:
            if k_old != j:  # rows before j are all placed: overwriting k_old <= j is safe
                f[k_old, :] = f[j, :]
                fi[k_old, :] = fi[j, :]
            for r in range(3):
                lo[r] = min(lo[r], f[k_old, r])
                hi[r] = max(hi[r], f[k_old, r])
            k_old += 1
        else:
            buf_f[k_act, :] = f[j, :]
            buf_i[k_act, :] = fi[j, :]
            k_act += 1
    for q in range(k_act):
        f[k_old + q, :] = buf_f[q, :]
        fi[k_old + q, :] = buf_i[q, :]
    return k_old - start, k_old - start + k_act
