"""Batched torch versions of f2..f5 and the in-hand images (docs/method.md §4), on the input's device.

They re-implement ``common/geometry.py`` (the single definition; read its docstring for the conventions:
crop offsets, bilinear zero padding, float32 voxel thresholds, the nearest-index rule with ROUND_BIAS, hole
filling, channel order) and agree with it to 1e-5. No per-sample loops and no host round trips: every index
is computed and gathered on the device.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from common.actions import ActionGrid
from common.geometry import CROP, HALF, ROUND_BIAS, bilinear_corners, hole_rule


def crop(hm: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """f2: axis-aligned 24×24 crops (B, 24, 24) of hm (B, H, W) at rows px−12..px+11, cols py−12..py+11."""
    b = hm.shape[0]
    padded = F.pad(hm, (HALF, HALF, HALF, HALF))
    offs = torch.arange(CROP, device=hm.device)
    rows = (px.long()[:, None] + offs)[:, :, None]
    cols = (py.long()[:, None] + offs)[:, None, :]
    return padded[torch.arange(b, device=hm.device)[:, None, None], rows, cols]


def _bilinear(hm: torch.Tensor, r: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Sample hm (B, H, W) at float pixel coordinates r, c (B, h, w), zero outside (as geometry._bilinear)."""
    b, h, w = hm.shape
    r0, c0 = torch.floor(r), torch.floor(c)
    fr, fc = (r - r0).float(), (c - c0).float()
    r0, c0 = r0.long(), c0.long()
    flat = hm.reshape(b, h * w)
    out = torch.zeros(r.shape, dtype=hm.dtype, device=hm.device)
    for dr, dc, wgt in bilinear_corners(fr, fc):
        rr, cc = r0 + dr, c0 + dc
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        idx = (rr.clamp(0, h - 1) * w + cc.clamp(0, w - 1)).reshape(b, -1)
        vals = flat.gather(1, idx).view(r.shape)
        out = out + torch.where(ok, vals, torch.zeros((), dtype=hm.dtype, device=hm.device)) * wgt
    return out


def rotated_crop(hm: torch.Tensor, px: torch.Tensor, py: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """f3 and the x-y-θ in-hand image: value at offset (u, v) = hm at (px, py) + Rz(θ)·(u, v); (B, 24, 24)."""
    u = torch.arange(CROP, device=hm.device, dtype=torch.float64) - HALF
    theta = theta.double()
    ct, st = torch.cos(theta)[:, None, None], torch.sin(theta)[:, None, None]
    uu, vv = u[None, :, None], u[None, None, :]
    r = px.double()[:, None, None] + ct * uu - st * vv
    c = py.double()[:, None, None] + st * uu + ct * vv
    return _bilinear(hm, r, c)


def euler_zyx(theta: torch.Tensor, phi: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    """R = Rz(θ)·Ry(φ)·Rx(ψ), (B, 3, 3) float64."""
    t, p, s = theta.double(), phi.double(), psi.double()
    ct, st, cp, sp, cs, ss = t.cos(), t.sin(), p.cos(), p.sin(), s.cos(), s.sin()
    rows = (
        (ct * cp, ct * sp * ss - st * cs, ct * sp * cs + st * ss),
        (st * cp, st * sp * ss + ct * cs, st * sp * cs - ct * ss),
        (-sp, cp * ss, cp * cs),
    )
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


def _voxel_offsets(device: torch.device) -> torch.Tensor:
    a = torch.arange(CROP, device=device, dtype=torch.float64) - HALF
    return torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1).reshape(-1, 3)  # (24³, 3)


def fill_holes(vox: torch.Tensor) -> torch.Tensor:
    """A voxel turns on when ≥ 4 of the 2×2×2 block starting at it are on; vox (B, 24, 24, 24) bool."""
    return hole_rule(vox, F.pad(vox.to(torch.int8), (0, 1, 0, 1, 0, 1)))


def projection(
    hm: torch.Tensor,
    px: torch.Tensor,
    py: torch.Tensor,
    z: torch.Tensor,
    theta: torch.Tensor,
    phi: torch.Tensor,
    psi: torch.Tensor,
    res: float,
) -> torch.Tensor:
    """f4/f5 and the 6-DOF in-hand image: orthographic projections (B, 3, 24, 24) of the voxelised crop in the
    gripper frame R = Rz(θ)·Ry(φ)·Rx(ψ), counts in [0, 24], channels = sums along gripper z, y, x."""
    b = hm.shape[0]
    c = crop(hm, px, py).float()
    k = torch.arange(CROP, device=hm.device, dtype=torch.float32) - HALF
    thresholds = z.float()[:, None] + k[None, :] * torch.tensor(res, dtype=torch.float32)
    occ = (c[:, :, :, None] > thresholds[:, None, None, :]).reshape(b, -1)
    q = torch.einsum("bmn,vn->bvm", euler_zyx(theta, phi, psi), _voxel_offsets(hm.device))
    idx = torch.floor(q + HALF + 0.5 + ROUND_BIAS).long()  # (B, 24³, 3)
    ok = ((idx >= 0) & (idx < CROP)).all(dim=-1)
    idx = idx.clamp(0, CROP - 1)
    flat = (idx[..., 0] * CROP + idx[..., 1]) * CROP + idx[..., 2]
    vox = (occ.gather(1, flat) & ok).view(b, CROP, CROP, CROP)
    vox = fill_holes(vox)
    return torch.stack([vox.sum(dim=3), vox.sum(dim=2), vox.sum(dim=1)], dim=1).float()


class LevelEncoder(torch.nn.Module):
    """f2..f_n from grid indices: ``forward(level, hm, action)`` gives the (C, 24, 24) image of level ``level``
    (2..n) for the partial action ``action`` (B, ≥ level − 1) = (px, py, θ, z, φ) indices on ``grid``.

    In 6-DOF the f2/f3 crops are scaled by 1/res (×300: metres → voxel units) to match the projections; in
    x-y-θ by ``xyt_crop_scale`` (``model.xyt_crop_scale``), and so is the in-hand image given to q2
    (``in_hand_scale``)."""

    def __init__(self, grid: ActionGrid, xyt_crop_scale: float = 1.0) -> None:
        super().__init__()
        self.action_space = grid.action_space
        self.res = grid.resolution
        self.crop_scale = xyt_crop_scale if grid.action_space == "xyt" else 1.0 / grid.resolution
        self.in_hand_scale = xyt_crop_scale if grid.action_space == "xyt" else 1.0
        for name in ("thetas", "zs", "phis"):
            self.register_buffer(
                name, torch.as_tensor(getattr(grid, name), dtype=torch.float64), persistent=False
            )

    def forward(self, level: int, hm: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if not 2 <= level <= (2 if self.action_space == "xyt" else 5):
            raise ValueError(f"level {level} does not exist in action space '{self.action_space}'")
        px, py = action[:, 0], action[:, 1]
        if level == 2:
            return crop(hm, px, py)[:, None] * self.crop_scale
        theta = self.thetas[action[:, 2]]
        if level == 3:
            return rotated_crop(hm, px, py, theta)[:, None] * self.crop_scale
        zero = torch.zeros_like(theta)
        phi = zero if level == 4 else self.phis[action[:, 4]]
        return projection(hm, px, py, self.zs[action[:, 3]], theta, phi, zero, self.res)


def in_hand_xyt(hm: torch.Tensor, px: torch.Tensor, py: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """H in x-y-θ: the pre-pick heightmap's crop at the pick pixel rotated by θ, (B, 1, 24, 24)."""
    return rotated_crop(hm, px, py, theta)[:, None]


def in_hand_6dof(
    hm: torch.Tensor,
    px: torch.Tensor,
    py: torch.Tensor,
    pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    res: float,
) -> torch.Tensor:
    """H in 6-DOF: the projection at the full pick pose ``pose`` = (z, θ, φ, ψ), (B, 3, 24, 24)."""
    z, theta, phi, psi = pose
    return projection(hm, px, py, z, theta, phi, psi, res)
