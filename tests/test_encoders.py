"""learner.encoders (batched torch) against common.geometry (numpy, the single definition) to 1e-5."""

import numpy as np
import pytest
import torch
from conftest import block_scene

from common import geometry as G
from common.actions import ActionGrid
from learner import encoders as E

GRID = ActionGrid("6dof")
RES = GRID.resolution


def random_actions(rng, b):
    """Random 6-DOF grid actions (px, py, θ, z, φ, ψ), pixels including the borders."""
    return np.stack([rng.integers(0, n, b) for n in GRID.sizes], axis=1)


def T(x):
    return torch.as_tensor(x)


def test_crop_and_rotated_crop_match_numpy():
    rng = np.random.default_rng(1)
    hm = block_scene(rng, 32)
    a = random_actions(rng, 32)
    a[:4, :2] = [[0, 0], [89, 89], [0, 89], [45, 3]]
    th = GRID.thetas[a[:, 2]]
    np.testing.assert_allclose(
        E.crop(T(hm), T(a[:, 0]), T(a[:, 1])).numpy(), G.crop(hm, a[:, 0], a[:, 1]), atol=1e-5
    )
    got = E.rotated_crop(T(hm), T(a[:, 0]), T(a[:, 1]), T(th)).numpy()
    np.testing.assert_allclose(got, G.rotated_crop(hm, a[:, 0], a[:, 1], th), atol=1e-5)
    continuous = rng.uniform(-np.pi, np.pi, 32)
    got = E.rotated_crop(T(hm), T(a[:, 0]), T(a[:, 1]), T(continuous)).numpy()
    np.testing.assert_allclose(got, G.rotated_crop(hm, a[:, 0], a[:, 1], continuous), atol=1e-5)


def test_projection_matches_numpy_on_every_grid_rotation():
    """All 8·7·7 grid rotations (including the ±π/6 angles whose voxels sit on rounding boundaries)."""
    rng = np.random.default_rng(2)
    th, ph, ps = (g.ravel() for g in np.meshgrid(GRID.thetas, GRID.phis, GRID.psis, indexing="ij"))
    b = th.shape[0]
    hm = block_scene(rng, b)
    px, py = rng.integers(0, 90, b), rng.integers(0, 90, b)
    z = GRID.zs[rng.integers(0, 16, b)]
    want = G.projection(hm, px, py, z, th, ph, ps, RES)
    got = E.projection(T(hm), T(px), T(py), T(z), T(th), T(ph), T(ps), RES).numpy()
    assert want.sum() > 0
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_level_encoder_matches_numpy_with_6dof_scaling():
    rng = np.random.default_rng(3)
    hm = block_scene(rng, 16)
    a = random_actions(rng, 16)
    enc = E.LevelEncoder(GRID)
    th, z, ph = GRID.thetas[a[:, 2]], GRID.zs[a[:, 3]], GRID.phis[a[:, 4]]
    zero = np.zeros(16)
    want = {
        2: G.crop(hm, a[:, 0], a[:, 1])[:, None] * 300.0,
        3: G.rotated_crop(hm, a[:, 0], a[:, 1], th)[:, None] * 300.0,
        4: G.projection(hm, a[:, 0], a[:, 1], z, th, zero, zero, RES),
        5: G.projection(hm, a[:, 0], a[:, 1], z, th, ph, zero, RES),
    }
    for level, w in want.items():
        np.testing.assert_allclose(enc(level, T(hm), T(a)).numpy(), w, atol=1e-5 * 300, rtol=1e-6)
    xyt = E.LevelEncoder(ActionGrid("xyt"))
    np.testing.assert_allclose(
        xyt(2, T(hm), T(a[:, :3])).numpy(), G.crop(hm, a[:, 0], a[:, 1])[:, None], atol=1e-5
    )
    with pytest.raises(ValueError, match="level 3"):
        xyt(3, T(hm), T(a[:, :3]))
    scaled = E.LevelEncoder(ActionGrid("xyt"), xyt_crop_scale=300.0)
    np.testing.assert_allclose(
        scaled(2, T(hm), T(a[:, :3])).numpy(), G.crop(hm, a[:, 0], a[:, 1])[:, None] * 300.0, atol=3e-3
    )
    assert scaled.in_hand_scale == 300.0 and enc.in_hand_scale == 1.0


def test_in_hand_images_match_numpy():
    rng = np.random.default_rng(4)
    hm = block_scene(rng, 8)
    a = random_actions(rng, 8)
    th, z, ph, ps = GRID.thetas[a[:, 2]], GRID.zs[a[:, 3]], GRID.phis[a[:, 4]], GRID.psis[a[:, 5]]
    got = E.in_hand_xyt(T(hm), T(a[:, 0]), T(a[:, 1]), T(th)).numpy()
    np.testing.assert_allclose(got, G.rotated_crop(hm, a[:, 0], a[:, 1], th)[:, None], atol=1e-5)
    got = E.in_hand_6dof(T(hm), T(a[:, 0]), T(a[:, 1]), (T(z), T(th), T(ph), T(ps)), RES).numpy()
    np.testing.assert_allclose(got, G.projection(hm, a[:, 0], a[:, 1], z, th, ph, ps, RES), atol=1e-5)


def test_euler_and_fill_holes_match_numpy():
    rng = np.random.default_rng(5)
    angles = rng.uniform(-np.pi, np.pi, (3, 10))
    np.testing.assert_allclose(E.euler_zyx(*map(T, angles)).numpy(), G.euler_zyx(*angles), atol=1e-12)
    vox = rng.random((2, 24, 24, 24)) < 0.4
    assert np.array_equal(E.fill_holes(T(vox)).numpy(), G.fill_holes(vox))
