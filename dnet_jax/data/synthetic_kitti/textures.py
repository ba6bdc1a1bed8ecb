"""Procedural textures: multi-scale spectral noise plus patterns, mip-mapped, wrapping."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def spectral_noise(rng: np.random.Generator, h: int, w: int, beta: float) -> np.ndarray:
    """Periodic noise with power spectrum ∝ 1/f^β, zero mean, unit std, (h, w) float32."""
    spec = np.fft.rfft2(rng.standard_normal((h, w)))
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec *= f ** (-beta / 2.0)
    spec[0, 0] = 0.0
    n = np.fft.irfft2(spec, s=(h, w))
    return ((n - n.mean()) / (n.std() + 1e-12)).astype(np.float32)


def _mips(img: np.ndarray, levels: int = 7) -> list[np.ndarray]:
    out = [np.ascontiguousarray(img, dtype=np.float32)]
    while len(out) < levels and min(out[-1].shape[:2]) >= 4:
        a = out[-1]
        out.append(cv2.resize(a, (a.shape[1] // 2, a.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return out


@dataclass
class Texture:
    """A mip-mapped RGB atlas; ``ppm`` texels per metre; wraps in both axes."""

    mips: list[np.ndarray]
    ppm: float

    def sample(self, col: np.ndarray, row: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear lookup at level-0 texel coordinates, LOD = log2(footprint·ppm); (N, 3)."""
        n = col.shape[0]
        if n == 0:
            return np.empty((0, 3), np.float32)
        top = len(self.mips) - 1
        lod = np.clip(
            np.log2(np.maximum(footprint * self.ppm, 1e-6)), 0.0, max(top - 1e-3, 0.0)
        ).astype(np.float32)
        l0 = lod.astype(np.int8)
        order = np.argsort(l0, kind="stable")  # radix sort for int8
        bounds = np.searchsorted(l0[order], np.arange(top + 2))
        cs, rs = col[order], row[order]
        a = np.empty((n, 3), np.float32)
        b = np.empty((n, 3), np.float32)
        for level in range(top + 1):
            i, j = bounds[level], bounds[level + 1]
            if i == j:
                continue
            a[i:j] = self._at(level, cs[i:j], rs[i:j])
            b[i:j] = self._at(min(level + 1, top), cs[i:j], rs[i:j])
        b -= a
        b *= (lod - l0)[order, None]
        a += b
        out = np.empty((n, 3), np.float32)
        out[order] = a
        return out

    def _at(self, level: int, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        s = 2.0**level
        return remap(self.mips[level], (col + 0.5) / s - 0.5, (row + 0.5) / s - 0.5)


def remap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of ``img`` at float pixel coordinates; (N,) -> (N, C)."""
    n = x.shape[0]
    width = 1024
    rows = max(1, -(-n // width))
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(
        img,
        mx.reshape(rows, width),
        my.reshape(rows, width),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.reshape(rows * width, -1)[:n]


def palette(rng, base, spread):
    return np.clip(np.asarray(base) + rng.uniform(-spread, spread, 3), 0.02, 0.98).astype(
        np.float32
    )


def ground_texture(
    rng,
    road_half: float,
    sidewalk: float,
    half_extent: float,
    ppm: float = 20.0,
    period: float = 24.0,
) -> Texture:
    """Road (asphalt, centre dashes, edge lines), kerbs, tiled sidewalks, verges over
    x ∈ [−half_extent, half_extent] (columns) and one z period (rows)."""
    rows, cols = int(period * ppm), int(2 * half_extent * ppm)
    z = (np.arange(rows) + 0.5) / ppm
    x = (np.arange(cols) + 0.5) / ppm - half_extent
    X, Z = np.meshgrid(x, z)
    ax = np.abs(X)
    fine, coarse, mid = (spectral_noise(rng, rows, cols, b) for b in (0.8, 3.2, 2.0))
    asphalt = palette(rng, [0.3, 0.3, 0.31], 0.06)
    img = asphalt * (1 + 0.18 * fine + 0.16 * coarse)[..., None]
    # repair patches
    for _ in range(rng.integers(2, 7)):
        px, pz = rng.uniform(-road_half, road_half), rng.uniform(0, period)
        sx, sz = rng.uniform(0.5, 2.5), rng.uniform(0.5, 4.0)
        m = (np.abs(X - px) < sx) & (np.abs(((Z - pz + period / 2) % period) - period / 2) < sz)
        img[m] *= rng.uniform(0.7, 1.25)
    paint = np.float32(rng.uniform(0.78, 0.92)) * (1 + 0.08 * fine)[..., None]
    dash_period = float(rng.choice([6.0, 8.0, 12.0]))
    dash_len = dash_period * rng.uniform(0.35, 0.6)
    centre = (ax < 0.07) & ((Z % dash_period) < dash_len)
    edge = (
        (ax > road_half - 0.45) & (ax < road_half - 0.3)
        if rng.random() < 0.8
        else np.zeros_like(centre)
    )
    wear = mid > -0.6
    img = np.where(((centre | edge) & wear)[..., None], paint, img)
    kerb = (ax >= road_half) & (ax < road_half + 0.25)
    img[kerb] = palette(rng, [0.62, 0.62, 0.6], 0.08) * (1 + 0.12 * fine[kerb])[:, None]
    tile = float(rng.choice([0.3, 0.4, 0.5, 0.6]))
    side = (ax >= road_half + 0.25) & (ax < road_half + sidewalk)
    ti = np.floor(X / tile).astype(np.int64) * 7919 + np.floor(Z / tile).astype(np.int64)
    tile_rand = np.random.default_rng(int(rng.integers(1 << 30))).uniform(0.85, 1.15, 4096)[
        ti % 4096
    ]
    grout = ((X / tile) % 1 < 0.07) | ((Z / tile) % 1 < 0.07)
    stone = palette(rng, [0.55, 0.5, 0.45], 0.12)
    sw = stone * (tile_rand * (1 + 0.1 * fine) * np.where(grout, 0.6, 1.0))[..., None]
    img = np.where(side[..., None], sw, img)
    verge = ax >= road_half + sidewalk
    grass = palette(rng, [0.3, 0.38, 0.2], 0.1)
    gv = grass * (1 + 0.3 * fine + 0.25 * coarse)[..., None]
    img = np.where(verge[..., None], gv, img)
    return Texture(_mips(np.clip(img, 0, 1)), ppm)


def facade_texture(
    rng, ppm: float = 16.0, period: float = 48.0, height: float = 24.0, haze: float = 0.0
) -> Texture:
    """Plaster walls with a window grid (rows = height above ground, columns = along z)."""
    rows, cols = int(height * ppm), int(period * ppm)
    y = (np.arange(rows) + 0.5) / ppm
    z = (np.arange(cols) + 0.5) / ppm
    Z, Y = np.meshgrid(z, y)
    n1, n2 = spectral_noise(rng, rows, cols, 1.0), spectral_noise(rng, rows, cols, 2.6)
    wall = palette(rng, [0.6, 0.55, 0.5], 0.2)
    img = wall * (1 + 0.1 * n1 + 0.15 * n2)[..., None]
    floor_h = rng.uniform(2.8, 3.6)
    spacing = period / max(1, round(period / rng.uniform(2.2, 3.8)))
    win_w = min(spacing * 0.7, rng.uniform(0.8, 1.6))
    win_h = rng.uniform(1.1, 1.8)
    sill = rng.uniform(0.7, 1.0)
    fy = Y % floor_h
    fz = Z % spacing
    window = (
        (fy > sill)
        & (fy < sill + win_h)
        & (fz > (spacing - win_w) / 2)
        & (fz < (spacing + win_w) / 2)
    )
    window &= Y > floor_h * (0.0 if rng.random() < 0.5 else 1.0)
    frame = (
        (fy > sill - 0.1)
        & (fy < sill + win_h + 0.1)
        & (fz > (spacing - win_w) / 2 - 0.1)
        & (fz < (spacing + win_w) / 2 + 0.1)
    )
    glass = palette(rng, [0.18, 0.22, 0.28], 0.06)
    img = np.where(
        frame[..., None], np.float32(rng.uniform(0.7, 0.95)) * (1 + 0.05 * n1)[..., None], img
    )
    img = np.where(window[..., None], glass * (1 + 0.25 * n2 + 0.1 * n1)[..., None], img)
    cornice = fy < 0.15
    img[cornice] *= 0.8
    if haze:
        img = img * (1 - haze) + haze * np.array([0.7, 0.75, 0.82], np.float32)
    return Texture(_mips(np.clip(img, 0, 1)), ppm)


def fence_texture(rng, ppm: float = 40.0, period: float = 8.0, height: float = 3.0) -> Texture:
    rows, cols = int(height * ppm), int(period * ppm)
    z = (np.arange(cols) + 0.5) / ppm
    y = (np.arange(rows) + 0.5) / ppm
    Z, Y = np.meshgrid(z, y)
    n = spectral_noise(rng, rows, cols, 1.2)
    slat = float(rng.choice([0.1, 0.125, 0.16, 0.2]))
    col = palette(rng, [0.45, 0.35, 0.25], 0.15)
    gap = (Z % slat) < slat * 0.25
    img = col * (1 + 0.15 * n)[..., None] * np.where(gap, 0.45, 1.0)[..., None]
    rail = (np.abs(Y - 0.4) < 0.05) | (np.abs(Y - 1.3) < 0.05)
    img[rail] *= 0.7
    return Texture(_mips(np.clip(img, 0, 1)), ppm)


def noise_texture(rng, ppm: float = 64.0, period: float = 4.0) -> Texture:
    n = int(period * ppm)
    a, b = spectral_noise(rng, n, n, 1.0), spectral_noise(rng, n, n, 2.5)
    g = np.clip(1 + 0.12 * a + 0.12 * b, 0.5, 1.5)
    return Texture(_mips(np.repeat(g[..., None], 3, axis=2)), ppm)
