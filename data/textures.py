"""Procedural materials for the demo site, evaluated per hit point (no texture images).

Every material maps surface coordinates (metres, from triplanar projection of the world hit
point) to linear RGB in 0..1. Patterns are rich at several scales on purpose: SIFT needs
texture on walls, and the floors are the "complex patterned floors" the perception pipeline
must cope with (tiles, diagonal tiles, carpet stripes). All randomness comes from a seeded
lattice, so a seed gives the same site every time.
"""

from __future__ import annotations

import numpy as np


class Noise:
    """Seeded value noise: bilinear interpolation (smoothstep) of a wrapping random lattice."""

    def __init__(self, seed: int, size: int = 512):
        rng = np.random.default_rng(seed)
        self.size = size
        self.lattice = rng.random((size, size), dtype=np.float32)

    def __call__(self, u: np.ndarray, v: np.ndarray, scale: float, offset: float = 0.0) -> np.ndarray:
        """Noise in 0..1 at surface coordinates (u, v) in metres, with features ~``scale`` m."""
        x = u / scale + offset * 97.13
        y = v / scale + offset * 57.71
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        m = self.size - 1
        i0, j0 = x0.astype(np.int64) & m, y0.astype(np.int64) & m
        i1, j1 = (i0 + 1) & m, (j0 + 1) & m
        L = self.lattice
        top = L[j0, i0] * (1 - fx) + L[j0, i1] * fx
        bottom = L[j1, i0] * (1 - fx) + L[j1, i1] * fx
        return (top * (1 - fy) + bottom * fy).astype(np.float32)

    def fbm(self, u: np.ndarray, v: np.ndarray, scales: tuple[float, ...], offset: float = 0.0) -> np.ndarray:
        """Sum of octaves (amplitude halves per octave), normalised to roughly 0..1."""
        total = np.zeros(np.shape(u), np.float32)
        weight = 0.0
        for k, s in enumerate(scales):
            a = 0.5 ** k
            total += a * self(u, v, s, offset + k)
            weight += a
        return total / weight


def _hash01(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """A deterministic pseudo-random value in 0..1 per integer cell (i, j)."""
    h = (i.astype(np.int64) * 73856093) ^ (j.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65535.0


def speckle(noise: Noise, u: np.ndarray, v: np.ndarray, salt: int, density: float = 0.25) -> np.ndarray:
    """Sharp-edged chips at three scales (terrazzo, stains, aggregate): -1, 0 or +1 per point.

    Blob-like, high-contrast detail is what SIFT's difference-of-Gaussians responds to.
    """
    out = np.zeros(np.shape(u), np.float32)
    for k, scale in enumerate((0.012, 0.03, 0.08, 0.2)):
        n = noise(u, v, scale, salt * 13 + k)
        out[n > 1 - density / 2] = 1.0
        out[n < density / 2] = -1.0
    return out


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1 - t[..., None]) + b * t[..., None]


def _rgb(c: tuple[float, float, float], n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(c, np.float32), (n, 3)).copy()


def material_color(material: str, u: np.ndarray, v: np.ndarray, noise: Noise, salt: int) -> np.ndarray:
    """Albedo of ``material`` at surface coordinates (u, v) in metres.

    Args:
        material: one of the names in :data:`MATERIALS`.
        u, v: (N,) float32 surface coordinates in metres.
        noise: the site's seeded noise.
        salt: a per-object integer so two walls of one material differ.
    Returns:
        (N, 3) float32 albedo in 0..1.
    """
    n = u.shape[0]
    fine = noise.fbm(u, v, (0.6, 0.2, 0.06, 0.02), salt)
    if material in ("tiles", "tiles_diagonal"):
        if material == "tiles_diagonal":
            u, v = (u + v) * 0.7071, (u - v) * 0.7071
        size = 0.4
        i, j = np.floor(u / size), np.floor(v / size)
        fu, fv = u / size - i, v / size - j
        pattern = ((i + j) % 2).astype(np.float32)
        accent = (_hash01(i, j, salt) > 0.8).astype(np.float32)
        base = _mix(_rgb((0.78, 0.74, 0.66), n), _rgb((0.35, 0.33, 0.36), n), pattern)
        base = _mix(base, _rgb((0.55, 0.22, 0.16), n), accent)
        base *= (0.8 + 0.4 * _hash01(i, j, salt + 1))[:, None]
        inset = (np.abs(fu - 0.5) < 0.18) & (np.abs(fv - 0.5) < 0.18) & (pattern < 0.5)
        base[inset] *= 0.75
        grout = (np.minimum(fu, 1 - fu) < 0.025) | (np.minimum(fv, 1 - fv) < 0.025)
        base *= (1 + 0.35 * speckle(noise, u, v, salt))[:, None]
        base[grout] = (0.2, 0.2, 0.2)
        return base * (0.75 + 0.5 * fine)[:, None]
    if material == "stripes":
        # Carpet: bands of varying width along v, fibre noise on top.
        band = np.floor(v / 0.18 + 0.6 * noise(u, v, 1.5, salt))
        tone = _hash01(band, np.zeros_like(band), salt)
        palette = np.array([(0.55, 0.15, 0.18), (0.75, 0.6, 0.35), (0.2, 0.25, 0.45), (0.5, 0.5, 0.48)], np.float32)
        base = palette[(tone * 3.999).astype(np.int64)]
        fibre = noise.fbm(u, v, (0.05, 0.015, 0.006), salt + 7)
        return base * (0.6 + 0.8 * fibre)[:, None] * (1 + 0.35 * speckle(noise, u, v, salt))[:, None]
    if material == "plaster":
        tint = np.array([0.75, 0.72, 0.66], np.float32) + np.random.default_rng(salt).uniform(-0.1, 0.1, 3)
        blotch = noise.fbm(u, v, (1.2, 0.4), salt + 11)
        base = tint[None, :].astype(np.float32) * (0.5 + 0.9 * fine[:, None]) * (0.7 + 0.5 * blotch[:, None])
        base *= (1 + 0.4 * speckle(noise, u, v, salt, density=0.3))[:, None]
        # A darker skirting board along the bottom 10 cm (v is the height on walls).
        base[v < 0.1] *= 0.45
        return base
    if material == "ceiling":
        base = _rgb((0.85, 0.85, 0.83), n) * (0.8 + 0.3 * fine)[:, None]
        grid = (np.abs(((u / 0.6) % 1) - 0.5) > 0.47) | (np.abs(((v / 0.6) % 1) - 0.5) > 0.47)
        base *= (1 + 0.3 * speckle(noise, u, v, salt, density=0.15))[:, None]
        base[grid] *= 0.6
        return base
    if material == "cardboard":
        base = _rgb((0.62, 0.45, 0.28), n) * (0.7 + 0.5 * fine)[:, None]
        print_mark = noise(u, v, 0.05, salt + 5) > 0.78
        base[print_mark] = (0.1, 0.1, 0.12)
        tape = np.abs(((u / 0.5) % 1) - 0.5) < 0.05
        base[tape] = base[tape] * 0.5 + 0.4
        return base
    if material == "plastic":
        hue = np.random.default_rng(salt).random()
        c = (0.2 + 0.6 * hue, 0.5 - 0.3 * hue, 0.25)
        return _rgb(c, n) * (0.8 + 0.4 * fine)[:, None]
    if material == "metal":
        return _rgb((0.16, 0.17, 0.19), n) * (0.8 + 0.5 * fine)[:, None]
    if material == "wood":
        grain = 0.5 + 0.5 * np.sin(u * 60 + 8 * noise(u, v, 0.3, salt))
        return _mix(_rgb((0.55, 0.36, 0.2), n), _rgb((0.38, 0.22, 0.11), n), grain.astype(np.float32)) * (
            0.85 + 0.3 * fine)[:, None]
    if material == "painting":
        # Smooth colourful blobs: three noise fields as colour channels.
        rgb = np.stack([noise.fbm(u, v, (0.3, 0.1, 0.03), salt + k) for k in range(3)], axis=1)
        return np.clip((rgb - 0.5) * 2.2 + 0.5, 0.02, 1.0)
    raise ValueError(f"unknown material {material!r}; expected one of {MATERIALS}")


MATERIALS = ("tiles", "tiles_diagonal", "stripes", "plaster", "ceiling", "cardboard", "plastic", "metal", "wood",
             "painting")

#: Specular strength and shininess per material (glossy highlights from the ceiling lights).
GLOSS: dict[str, tuple[float, float]] = {
    "tiles": (0.3, 30.0), "tiles_diagonal": (0.3, 30.0), "plastic": (0.3, 30.0), "metal": (0.5, 20.0),
    "painting": (0.15, 80.0),
}
