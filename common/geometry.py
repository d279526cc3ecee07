"""SE(3) helpers and the crop / rotated crop / voxel projection of docs/method.md §4, in batched numpy.

These are the single definition of f2..f5 and of the in-hand image H. The simulator calls them on one
heightmap at a time (B = 1); ``learner.encoders`` re-implements them in batched torch and is tested against
this file to 1e-5. Conventions shared by both:

- Crop offsets: crop index a ∈ [0, 24) is offset u = a − 12 pixels from the centre pixel (px, py), so rows
  px−12..px+11 and columns py−12..py+11 (rows = x, columns = y).
- Rotated crop: the value at offset (u, v) is the heightmap at (px, py) + Rz(θ)·(u, v), bilinear over pixel
  centres, zero outside the image (torch: ``grid_sample(..., align_corners=True, padding_mode="zeros")``).
- Voxels: voxel (a, b, k) of the crop is occupied when crop[a, b] > z + (k − 12)·res (solid below the
  surface), thresholds computed in float32 as ``z + (k − 12)·res``. A gripper-frame voxel w = (i, j, k) − 12
  takes the occupancy of the crop voxel nearest to R·w, R = Rz(θ)·Ry(φ)·Rx(ψ) (index = floor(R·w + 12 + 0.5 +
  ROUND_BIAS)), zero outside. Single-voxel holes are then filled: a voxel turns on when at least 4 of the 8
  voxels of the 2×2×2 block starting at it are on. The three channels sum the grid along the gripper's
  z, y and x axes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, TypeVar

import numpy as np

if TYPE_CHECKING:
    from common.config import EnvConfig

ArrayT = TypeVar("ArrayT")  # a numpy array or a torch tensor
CROP = 24
HALF = CROP // 2
# Grid angles put some rotated voxel centres exactly on a rounding boundary (sin(π/6)·odd = k + 0.5); this
# bias moves the boundary off them so float32 and float64 implementations agree.
ROUND_BIAS = 1e-3
PICK_WINDOW = 4  # half-width (px) of the heuristic-z window: rows px−4..px+3 (8×8)
# Wider windows when placing a held elongated object, so its whole footprint is considered: the simulator's
# heuristic (``heuristic_window``) and the action mask's reach for places (common.masks) both read them.
PLACE_WINDOWS = {"brick": 18, "random_brick": 18, "roof": 13}
PICK_MIN_Z = 0.01  # m: the lowest pick height the heuristic gives


def euler_zyx(
    theta: np.ndarray | float, phi: np.ndarray | float = 0.0, psi: np.ndarray | float = 0.0
) -> np.ndarray:
    """Rotation matrices R = Rz(θ)·Ry(φ)·Rx(ψ), shape (..., 3, 3), float64."""
    t, p, s = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float), np.asarray(psi, float))
    ct, st, cp, sp, cs, ss = np.cos(t), np.sin(t), np.cos(p), np.sin(p), np.cos(s), np.sin(s)
    r = np.empty(t.shape + (3, 3))
    r[..., 0, 0] = ct * cp
    r[..., 0, 1] = ct * sp * ss - st * cs
    r[..., 0, 2] = ct * sp * cs + st * ss
    r[..., 1, 0] = st * cp
    r[..., 1, 1] = st * sp * ss + ct * cs
    r[..., 1, 2] = st * sp * cs - ct * ss
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * ss
    r[..., 2, 2] = cp * cs
    return r


def matrix_to_euler_zyx(r: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``euler_zyx`` for one matrix (θ, φ, ψ), φ in [−π/2, π/2]."""
    phi = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    theta = float(np.arctan2(r[1, 0], r[0, 0]))
    psi = float(np.arctan2(r[2, 1], r[2, 2]))
    return theta, phi, psi


def quaternion_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) quaternion of a rotation matrix, pybullet's order."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


def _batch(hm: np.ndarray, *params: np.ndarray | float) -> tuple[np.ndarray, ...]:
    hm = np.asarray(hm, dtype=np.float32)
    if hm.ndim == 2:
        hm = hm[None]
    if hm.ndim != 3:
        raise ValueError(f"heightmap must have shape (H, W) or (B, H, W), got {hm.shape}")
    b = hm.shape[0]
    return (hm,) + tuple(np.broadcast_to(np.asarray(p), (b,)) for p in params)


def crop(hm: np.ndarray, px: np.ndarray | int, py: np.ndarray | int) -> np.ndarray:
    """f2: axis-aligned 24×24 crops around pixels (px, py), zero outside; (B, 24, 24) float32."""
    hm, px, py = _batch(hm, px, py)
    b, h, w = hm.shape
    padded = np.zeros((b, h + CROP, w + CROP), dtype=np.float32)
    padded[:, HALF : HALF + h, HALF : HALF + w] = hm
    offs = np.arange(CROP)
    rows = (px.astype(np.int64)[:, None] + offs)[:, :, None]
    cols = (py.astype(np.int64)[:, None] + offs)[:, None, :]
    return padded[np.arange(b)[:, None, None], rows, cols]


def bilinear_corners(fr: ArrayT, fc: ArrayT) -> tuple[tuple[int, int, ArrayT], ...]:
    """The four pixels around a sample at fractional offsets (fr, fc) from its floor pixel, as (row offset,
    column offset, weight); numpy arrays or torch tensors alike."""
    return ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc))


def _bilinear(hm: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Sample hm (B, H, W) at float pixel coords r, c (B, ...), zero outside."""
    b, h, w = hm.shape
    r0, c0 = np.floor(r), np.floor(c)
    fr, fc = (r - r0).astype(np.float32), (c - c0).astype(np.float32)
    r0, c0 = r0.astype(np.int64), c0.astype(np.int64)
    bidx = np.arange(b).reshape((b,) + (1,) * (r.ndim - 1))
    out = np.zeros(r.shape, dtype=np.float32)
    for dr, dc, wgt in bilinear_corners(fr, fc):
        rr, cc = r0 + dr, c0 + dc
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        out += np.where(ok, hm[bidx, np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)], 0.0) * wgt
    return out


def rotated_crop(
    hm: np.ndarray, px: np.ndarray | int, py: np.ndarray | int, theta: np.ndarray | float
) -> np.ndarray:
    """f3 and the x-y-θ in-hand image: the crop in the gripper's θ frame, bilinear; (B, 24, 24) float32."""
    hm, px, py, theta = _batch(hm, px, py, theta)
    u = (np.arange(CROP) - HALF).astype(np.float64)
    ct, st = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
    uu, vv = u[None, :, None], u[None, None, :]
    r = px[:, None, None] + ct * uu - st * vv
    c = py[:, None, None] + st * uu + ct * vv
    return _bilinear(hm, r, c)


def voxel_thresholds(z: np.ndarray, res: float) -> np.ndarray:
    """Heights (B, 24) of the voxel levels k = 0..23 around z, computed in float32."""
    k = (np.arange(CROP) - HALF).astype(np.float32)
    return np.asarray(z, dtype=np.float32)[:, None] + k[None, :] * np.float32(res)


def gripper_voxel_indices(rot: np.ndarray) -> np.ndarray:
    """For each gripper-frame voxel, the index of the nearest crop voxel: (B, 24, 24, 24, 3) int64."""
    w = np.stack(np.meshgrid(*(np.arange(CROP) - HALF,) * 3, indexing="ij"), axis=-1).astype(np.float64)
    q = np.einsum("bmn,ijkn->bijkm", rot, w)
    return np.floor(q + HALF + 0.5 + ROUND_BIAS).astype(np.int64)


def fill_holes(vox: np.ndarray) -> np.ndarray:
    """Turn a voxel on when ≥ 4 of the 2×2×2 block starting at it are on; (B, 24, 24, 24) bool."""
    return hole_rule(vox, np.pad(vox.astype(np.int8), ((0, 0), (0, 1), (0, 1), (0, 1))))


def hole_rule(vox: ArrayT, padded: ArrayT) -> ArrayT:
    """The hole-filling rule on numpy arrays or torch tensors alike: ``vox`` (B, 24, 24, 24) bool, ``padded``
    the same as int8 with one zero plane appended on each spatial axis."""
    count = sum(
        padded[:, di : di + CROP, dj : dj + CROP, dk : dk + CROP]
        for di in (0, 1)
        for dj in (0, 1)
        for dk in (0, 1)
    )
    return vox | (count >= 4)


def projection(
    hm: np.ndarray,
    px: np.ndarray | int,
    py: np.ndarray | int,
    z: np.ndarray | float,
    theta: np.ndarray | float,
    phi: np.ndarray | float,
    psi: np.ndarray | float,
    res: float,
) -> np.ndarray:
    """f4/f5 and the 6-DOF in-hand image: orthographic projections of the voxelised crop in the gripper
    frame, (B, 3, 24, 24) float32 counts in [0, 24]."""
    hm, px, py, z, theta, phi, psi = _batch(hm, px, py, z, theta, phi, psi)
    c = crop(hm, px, py)
    occ = c[:, :, :, None] > voxel_thresholds(z, res)[:, None, None, :]
    idx = gripper_voxel_indices(euler_zyx(theta, phi, psi))
    ok = np.all((idx >= 0) & (idx < CROP), axis=-1)
    idx = np.clip(idx, 0, CROP - 1)
    b = np.arange(hm.shape[0])[:, None, None, None]
    vox = occ[b, idx[..., 0], idx[..., 1], idx[..., 2]] & ok
    vox = fill_holes(vox)
    return np.stack([vox.sum(axis=3), vox.sum(axis=2), vox.sum(axis=1)], axis=1).astype(np.float32)


def heuristic_window(primitive: str, held: str | None) -> int:
    """Half-width (px) of the heuristic-z window for ``primitive`` ("pick" or "place") with ``held`` (the held
    object's kind, None when the gripper is empty): ``PLACE_WINDOWS`` for placing a held brick or roof, else
    ``PICK_WINDOW``. The one definition the simulator's z and the action mask share."""
    if primitive == "place" and held is not None:
        return PLACE_WINDOWS.get(held, PICK_WINDOW)
    return PICK_WINDOW


def heuristic_z(
    heightmap: np.ndarray, px: int, py: int, primitive: str, cfg: EnvConfig, half: int = PICK_WINDOW
) -> float:
    """The x-y-θ gripper height (docs/environment.md §2), one definition for the simulator and the policy
    server: the highest point in rows px−half..px+half−1 and columns py−half..py+half−1 (clipped to the
    image), minus ``cfg.pick_z_offset`` (at least ``PICK_MIN_Z``) for a pick, plus ``cfg.place_z_offset`` for a
    place. The simulator widens ``half`` when placing a held brick or roof (it knows what it holds)."""
    n = heightmap.shape[0]
    window = heightmap[max(px - half, 0) : min(px + half, n), max(py - half, 0) : min(py + half, n)]
    top = float(window.max()) if window.size else 0.0
    if primitive == "pick":
        return max(top - cfg.pick_z_offset, PICK_MIN_Z)
    return top + cfg.place_z_offset


def heightmap_from_points(points_xyz: np.ndarray, cfg: EnvConfig) -> np.ndarray:
    """A camera's point cloud as the simulator's heightmap: (size, size) float32 metres above the floor.

    ``points_xyz`` (N, 3) are metres in the workspace frame (x, y on the table, z up from its surface), e.g. a
    depth camera's points moved by its calibrated extrinsics; ``cfg`` has ``workspace_x``, ``workspace_y`` and
    ``heightmap_size`` (an ``EnvConfig``). Like the simulator's top-down orthographic render, pixel (i, j)
    (rows = x, columns = y) reads the height at its centre x = x_min + (i + 0.5)·res, y = y_min + (j + 0.5)·res:
    the point nearest to that centre in x-y among those inside the pixel. Pixels without points read 0 (the
    floor; fill occlusion holes before calling this when they matter), points outside the workspace are
    ignored and heights below the floor clip to 0.
    """
    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    n = int(cfg.heightmap_size)
    (x0, x1), (y0, y1) = cfg.workspace_x, cfg.workspace_y
    res_x, res_y = (x1 - x0) / n, (y1 - y0) / n
    fi, fj = (pts[:, 0] - x0) / res_x, (pts[:, 1] - y0) / res_y
    i, j = np.floor(fi).astype(np.int64), np.floor(fj).astype(np.int64)
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    i, j, fi, fj, z = i[inside], j[inside], fi[inside], fj[inside], pts[inside, 2]
    cell = i * n + j
    off_centre = (fi - i - 0.5) ** 2 + (fj - j - 0.5) ** 2
    order = np.lexsort((off_centre, cell))  # by cell, nearest to the centre first
    first = order[np.unique(cell[order], return_index=True)[1]]
    hm = np.zeros(n * n, dtype=np.float32)
    hm[cell[first]] = np.maximum(z[first], 0.0)
    return hm.reshape(n, n)
