"""Smooth seeded 3D value noise, the source of wrinkles and hair irregularity (pure numpy)."""

from __future__ import annotations

import numpy as np


def value_noise(points: np.ndarray, *, period: float, seed: int, anisotropy=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Smooth noise in [-1, 1] at ``points (N, 3)`` (metres): a random lattice of spacing ``period``
    (scaled per axis by ``anisotropy``) interpolated with a smoothstep. Deterministic in ``seed``."""
    p = np.asarray(points, dtype=np.float64) / (period * np.asarray(anisotropy, dtype=np.float64))
    base = np.floor(p).astype(np.int64)
    frac = p - base
    s = frac * frac * (3.0 - 2.0 * frac)
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = s[:, 0] if dx else 1.0 - s[:, 0]
        for dy in (0, 1):
            wy = s[:, 1] if dy else 1.0 - s[:, 1]
            for dz in (0, 1):
                wz = s[:, 2] if dz else 1.0 - s[:, 2]
                out += wx * wy * wz * _lattice(base + (dx, dy, dz), seed)
    return out


def _lattice(ijk: np.ndarray, seed: int) -> np.ndarray:
    """Hash integer lattice points to values in [-1, 1] (stateless, so any region is consistent)."""
    mix = np.int64((int(seed) * 2654435761) % (1 << 31))
    h = (ijk[:, 0] * 73856093) ^ (ijk[:, 1] * 19349663) ^ (ijk[:, 2] * 83492791) ^ mix
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float64) / 32767.5 - 1.0


def fractal_noise(points: np.ndarray, *, period: float, seed: int, octaves: int = 3,
                  anisotropy=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Sum of ``octaves`` value-noise layers, each half the period and amplitude of the last (~[-1, 1])."""
    total, norm = np.zeros(len(points)), 0.0
    for k in range(octaves):
        amp = 0.5 ** k
        total += amp * value_noise(points, period=period * 0.5 ** k, seed=seed + 101 * k, anisotropy=anisotropy)
        norm += amp
    return total / norm
