"""2-D Perlin noise for heightmap observations (``EnvConfig.perlin_noise`` > 0), vectorised numpy."""

from __future__ import annotations

import numpy as np


def perlin(size: int, cells: int, rng: np.random.Generator) -> np.ndarray:
    """(size, size) float32 gradient noise in about [−1, 1] with ``cells`` lattice cells per side."""
    angles = rng.uniform(0.0, 2.0 * np.pi, size=(cells + 1, cells + 1))
    grad = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    t = (np.arange(size) + 0.5) * cells / size
    i0 = np.floor(t).astype(np.int64)
    f = t - i0
    fr, fc = f[:, None], f[None, :]
    r0, c0 = i0[:, None], i0[None, :]

    def corner(dr: int, dc: int) -> np.ndarray:
        g = grad[r0 + dr, c0 + dc]
        return g[..., 0] * (fr - dr) + g[..., 1] * (fc - dc)

    def fade(x: np.ndarray) -> np.ndarray:
        return x * x * x * (x * (6.0 * x - 15.0) + 10.0)

    ur, uc = fade(fr), fade(fc)
    top = corner(0, 0) * (1 - uc) + corner(0, 1) * uc
    bottom = corner(1, 0) * (1 - uc) + corner(1, 1) * uc
    return (np.sqrt(2.0) * (top * (1 - ur) + bottom * ur)).astype(np.float32)
