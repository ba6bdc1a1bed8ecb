"""Vectorised numpy ray casting (one ray per pixel centre) and shading of a :class:`Scene`.

Structure of arrays on a 2-D ray grid; boxes are tested only inside their screen rectangles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from dnet_jax.data.synthetic_kitti.rig import LIDAR_MAX_RANGE
from dnet_jax.data.synthetic_kitti.scene import BODY, BOX, GLASS, GROUND, SKY, WALL, Boxes, Scene
from dnet_jax.data.synthetic_kitti.textures import remap

_EDGES = np.array(
    [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6), (5, 7), (6, 7)]
)


@dataclass
class Hits:
    t: np.ndarray  # (R, C) ray parameter (z-depth for camera rays, range for unit rays), inf = sky
    mat: np.ndarray  # (R, C) SKY/GROUND/WALL/BOX
    ref: np.ndarray  # (R, C) global wall segment or box index, −1 otherwise


def rotate(R: np.ndarray, d: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``R @ d`` for a direction field given as three broadcastable component arrays."""
    return [R[i, 0] * d[0] + R[i, 1] * d[1] + R[i, 2] * d[2] for i in range(3)]


def cast(
    origin: np.ndarray, d: Sequence[np.ndarray], scene: Scene, boxes: Boxes, rects=None
) -> Hits:
    """Nearest surface along the rays ``origin + t·d`` (world frame).

    Args:
      d: three (R, C) arrays, the ray directions' x, y, z.
      rects: per box ``(r0, r1, c0, c1)`` (exclusive ends) of the grid that can see it, or None
        for an invisible box; ``rects=None`` tests every box on the whole grid.
    """
    dx, dy, dz = (np.ascontiguousarray(a, dtype=np.float64) for a in d)
    shape = dx.shape
    inv = [1.0 / np.where(np.abs(a) < 1e-12, 1e-12, a) for a in (dx, dy, dz)]
    t = np.where(dy > 1e-12, -origin[1] * inv[1], np.inf)
    if scene.grade is not None:  # the level piece ends at z_b; the graded plane takes over
        z_b, g = scene.grade
        with np.errstate(invalid="ignore"):
            t = np.where(origin[2] + t * dz < z_b, t, np.inf)
            den = dy + g * dz
            t2 = -(origin[1] + g * (origin[2] - z_b)) / np.where(np.abs(den) < 1e-12, 1e-12, den)
            t = np.where((t2 > 1e-6) & (origin[2] + t2 * dz >= z_b) & (t2 < t), t2, t)
    mat = np.where(np.isfinite(t), np.int8(GROUND), np.int8(SKY)).astype(np.int8)
    ref = np.full(shape, -1, np.int64)
    w = scene.walls
    for p in range(len(w.x)):
        facing = dx * w.side[p] > 1e-12
        cols = np.nonzero(facing.any(axis=0))[0]  # only columns with rays towards the plane
        if cols.size == 0:
            continue
        sl = (slice(None), slice(cols[0], cols[-1] + 1))
        tw = (w.x[p] - origin[0]) * inv[0][sl]
        y = origin[1] + tw * dy[sl]
        z = origin[2] + tw * dz[sl]
        b = w.bounds[p]
        seg = np.searchsorted(b, z, side="right") - 1
        inside = (seg >= 0) & (seg < len(b) - 1)
        seg = np.clip(seg, 0, len(b) - 2) + w.seg_start[p]
        tcur = t[sl]
        y_g = scene.ground_y(z)
        ok = facing[sl] & (tw < tcur) & inside & (y <= y_g) & (y >= y_g - w.heights[seg])
        tcur[ok] = tw[ok]
        mat[sl][ok] = WALL
        ref[sl][ok] = seg[ok]
    full = (0, shape[0], 0, shape[1])
    for k in range(len(boxes.lo)):
        rect = full if rects is None else rects[k]
        if rect is None:
            continue
        sl = (slice(rect[0], rect[1]), slice(rect[2], rect[3]))
        tmin = np.full(t[sl].shape, -np.inf)
        tmax = np.full(t[sl].shape, np.inf)
        for a in range(3):
            iv = inv[a][sl]
            ta = (boxes.lo[k, a] - origin[a]) * iv
            tb = (boxes.hi[k, a] - origin[a]) * iv
            tmin = np.maximum(tmin, np.minimum(ta, tb))
            tmax = np.minimum(tmax, np.maximum(ta, tb))
        tc = t[sl]
        hit = (tmax >= tmin) & (tmin > 1e-6) & (tmin < tc)
        if hit.any():
            tc[hit] = tmin[hit]
            mat[sl][hit] = BOX
            ref[sl][hit] = k
    return Hits(t, mat, ref)


def _corners(boxes: Boxes) -> np.ndarray:
    """(N, 8, 3) box corners; bit a of the corner index selects ``hi`` on axis a."""
    bits = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], bool)
    return np.where(bits[None], boxes.hi[:, None], boxes.lo[:, None])


def box_rects(
    boxes: Boxes,
    R: np.ndarray,
    centre: np.ndarray,
    K: np.ndarray,
    h: int,
    w: int,
    max_range: float = 150.0,
    near: float = 0.05,
):
    """Each box's screen bounding rectangle ``(r0, r1, c0, c1)`` (None when off screen).

    The box is clipped to ``z ≥ near`` (corners in front plus edge crossings), then its points
    are projected; a pinhole maps segments to segments, so the rectangle is conservative.
    """
    cam = (_corners(boxes) - centre) @ R  # X_c = Rᵀ (X − c), row form
    out = []
    for k in range(len(boxes.lo)):
        P = cam[k]
        zs = P[:, 2]
        if (zs <= near).all() or np.sqrt((P * P).sum(1)).min() > max_range:
            out.append(None)
            continue
        pts = [P[zs > near]]
        a, b = P[_EDGES[:, 0]], P[_EDGES[:, 1]]
        za, zb = a[:, 2], b[:, 2]
        cross = (za - near) * (zb - near) < 0
        if cross.any():
            s = (near - za[cross]) / (zb[cross] - za[cross])
            pts.append(a[cross] + s[:, None] * (b[cross] - a[cross]))
        Q = np.concatenate(pts)
        u = K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2]
        v = K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]
        c0, c1 = max(0, int(np.floor(u.min())) - 1), min(w, int(np.ceil(u.max())) + 2)
        r0, r1 = max(0, int(np.floor(v.min())) - 1), min(h, int(np.ceil(v.max())) + 2)
        out.append((r0, r1, c0, c1) if c0 < c1 and r0 < r1 else None)
    return out


def lidar_rects(
    boxes: Boxes,
    A_world: np.ndarray,
    origin: np.ndarray,
    az: np.ndarray,
    n_beams: int,
    max_range: float = LIDAR_MAX_RANGE,
):
    """Each box's azimuth interval on the (beam, azimuth) grid, all beams (None when unseen).

    The top view of a box is a convex polygon; when it lies in front of the scanner its
    azimuth extremes are at corners, so the interval is conservative.
    """
    v = (_corners(boxes) - origin) @ A_world  # velodyne-frame corners
    out = []
    n_az = len(az)
    for k in range(len(boxes.lo)):
        P = v[k]
        if (P[:, 0] <= 0).all() or np.sqrt((P * P).sum(1)).min() > max_range:
            out.append(None)
            continue
        if (P[:, 0] <= 0).any():
            out.append((0, n_beams, 0, n_az))
            continue
        a = np.arctan2(P[:, 1], P[:, 0])
        c0 = max(0, int(np.searchsorted(az, a.min(), side="left")) - 1)
        c1 = min(n_az, int(np.searchsorted(az, a.max(), side="right")) + 1)
        out.append((0, n_beams, c0, c1) if c0 < c1 else None)
    return out


# --------------------------------------------------------------------------------------------
# Shading


def shade(
    origin: np.ndarray,
    d: Sequence[np.ndarray],
    hits: Hits,
    scene: Scene,
    boxes: Boxes,
    fx: float,
    rects=None,
) -> np.ndarray:
    """RGB in [0, 1], (R·C, 3), of camera rays (directions with camera-z = 1, so t = z-depth).

    ``rects`` (the boxes' screen rectangles) enables contact shadows under vehicles."""
    dx, dy, dz = (np.ascontiguousarray(a).ravel() for a in d)
    t = hits.t.ravel()
    mat = hits.mat.ravel()
    ref = hits.ref.ravel()
    n = t.shape[0]
    rgb = np.zeros((n, 3), np.float32)
    norm_d = np.sqrt(dx * dx + dy * dy + dz * dz)
    tf = np.where(np.isfinite(t), t, 0.0)
    Px, Py, Pz = origin[0] + tf * dx, origin[1] + tf * dy, origin[2] + tf * dz
    amb = scene.ambient

    def footprint(idx, cos):  # metres per pixel on the surface, widened at grazing angles
        return t[idx] / fx / np.sqrt(np.maximum(np.abs(cos), 0.03))

    s = np.nonzero(mat == SKY)[0]
    if s.size:
        el = np.clip(-dy[s] / norm_d[s], -0.2, 1.0)
        a = (np.clip(el / 0.6, 0, 1) ** 0.7)[:, None]
        col = scene.sky_horizon * (1 - a) + scene.sky_zenith * a
        az = np.arctan2(dx[s], dz[s])
        cl = remap(
            scene.clouds,
            ((az / (2 * np.pi)) % 1.0) * scene.clouds.shape[1],
            np.clip(el, 0, 1) * (scene.clouds.shape[0] - 1),
        )
        rgb[s] = col * (1 - 0.8 * cl) + 0.76 * cl
    g = np.nonzero(mat == GROUND)[0]
    if g.size:
        tex = scene.ground_tex
        gx, gz = Px[g], Pz[g]
        col = np.clip((gx + scene.ground_half) * tex.ppm - 0.5, 0, tex.mips[0].shape[1] - 1)
        alb = tex.sample(col, gz * tex.ppm - 0.5, footprint(g, dy[g] / norm_d[g]))
        ax = np.abs(gx)
        wall_x = scene.road_half + scene.sidewalk
        shade_g = (1 - 0.35 * np.exp(-np.abs(ax - wall_x) / 0.6) * (ax < wall_x)) * (
            amb + (1 - amb) * max(0.0, -scene.sun[1])
        )
        if rects is not None:  # contact shadows around the base of visible vehicles
            hh, ww = hits.t.shape
            occl = np.ones((hh, ww))
            Px2, Pz2, g2 = Px.reshape(hh, ww), Pz.reshape(hh, ww), (mat == GROUND).reshape(hh, ww)
            base = boxes.hi[:, 1] - scene.ground_y(0.5 * (boxes.lo[:, 2] + boxes.hi[:, 2]))
            for k in np.nonzero((boxes.inst > 0) & (base > -0.2))[0]:
                if rects[k] is None:
                    continue
                r0, r1, c0, c1 = rects[k]
                win = (slice(r0, min(hh, r1 + 6)), slice(max(0, c0 - 6), min(ww, c1 + 6)))
                lo, hi = boxes.lo[k], boxes.hi[k]
                x, z = Px2[win], Pz2[win]
                dxo = np.maximum(np.maximum(lo[0] - x, x - hi[0]), 0)
                dzo = np.maximum(np.maximum(lo[2] - z, z - hi[2]), 0)
                m = g2[win] & (dxo < 0.3) & (dzo < 0.3)
                if m.any():
                    occl[win][m] *= 0.35 + 0.65 * np.clip(np.hypot(dxo[m], dzo[m]) / 0.3, 0, 1)
            shade_g = shade_g * occl.ravel()[g]
        rgb[g] = alb * shade_g[:, None].astype(np.float32)
    wl = np.nonzero(mat == WALL)[0]
    if wl.size:
        w = scene.walls
        seg = ref[wl]
        plane = np.searchsorted(w.seg_start, seg, side="right") - 1
        lam = (amb + (1 - amb) * np.maximum(0.0, -w.side[plane] * scene.sun[0])).astype(np.float32)
        fp = footprint(wl, dx[wl] / norm_d[wl])
        tex_idx = np.asarray(w.textures)[seg]
        for ti in np.unique(tex_idx):
            m = np.nonzero(tex_idx == ti)[0]
            tex = scene.wall_tex[ti]
            sm = seg[m]
            col = (Pz[wl[m]] + w.offsets[sm]) * tex.ppm - 0.5
            up = scene.ground_y(Pz[wl[m]]) - Py[wl[m]]  # height above the road
            row = np.clip(up * tex.ppm - 0.5, 0, tex.mips[0].shape[0] - 1)
            rgb[wl[m]] = tex.sample(col, row, fp[m]) * w.tints[sm] * lam[m, None]
    bx = np.nonzero(mat == BOX)[0]
    if bx.size:
        k = ref[bx]
        lo, hi = boxes.lo[k], boxes.hi[k]
        Pb = np.stack([Px[bx], Py[bx], Pz[bx]], axis=1)
        dlo, dhi = np.abs(Pb - lo), np.abs(Pb - hi)
        axis = np.argmin(np.minimum(dlo, dhi) / np.maximum(hi - lo, 1e-6), axis=1)
        ar = np.arange(len(bx))
        sign = np.where(dhi[ar, axis] < dlo[ar, axis], 1.0, -1.0)
        local = Pb - lo
        u = np.where(axis == 0, local[:, 2], local[:, 0])
        v = np.where(axis == 1, local[:, 2], local[:, 1])
        dcomp = np.stack([dx[bx], dy[bx], dz[bx]], axis=1)[ar, axis]
        tex = scene.box_tex
        nse = tex.sample(u * tex.ppm - 0.5, v * tex.ppm - 0.5, footprint(bx, dcomp / norm_d[bx]))
        alb = boxes.albedo[k] * nse
        bm = boxes.mat[k]
        glass = bm == GLASS
        alb[glass] = (
            np.array([0.12, 0.14, 0.18], np.float32) * nse[glass]
            + 0.15 * ((axis[glass] == 1) & (sign[glass] < 0))[:, None]
        )
        band = (bm == BODY) & (axis != 1) & (local[:, 1] > (hi[:, 1] - lo[:, 1]) - 0.25)
        alb[band] *= 0.45  # bumper / wheel band near the ground
        lam = amb + (1 - amb) * np.maximum(0.0, sign * scene.sun[axis])
        rgb[bx] = alb * lam[:, None].astype(np.float32)
    return np.clip(rgb * scene.sun_colour, 0, 1)
