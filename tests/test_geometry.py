"""Numpy geometry of docs/method.md §4: crops, rotated crops, voxel projections, rotations."""

import numpy as np

from common import geometry as g

RES = 1.0 / 300.0


def test_euler_round_trip_and_orthonormal():
    rng = np.random.default_rng(0)
    for _ in range(20):
        t, p, s = rng.uniform(-np.pi, np.pi), rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)
        r = g.euler_zyx(t, p, s)
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
        assert np.allclose(g.matrix_to_euler_zyx(r), (t, p, s))
    # Rz(θ) alone rotates x towards y
    assert np.allclose(g.euler_zyx(np.pi / 2) @ [1, 0, 0], [0, 1, 0])


def test_quaternion_matches_matrix():
    rng = np.random.default_rng(1)
    for _ in range(20):
        r = g.euler_zyx(*rng.uniform(-1, 1, 3))
        x, y, z, w = g.quaternion_from_matrix(r)
        q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
        assert np.allclose(q, r)


def test_crop_window_and_zero_padding():
    hm = np.arange(90 * 90, dtype=np.float32).reshape(90, 90)
    c = g.crop(hm, 40, 50)[0]
    assert (
        c.shape == (24, 24) and c[0, 0] == hm[28, 38] and c[23, 23] == hm[51, 61] and c[12, 12] == hm[40, 50]
    )
    edge = g.crop(hm, 0, 89)[0]
    assert np.all(edge[:12] == 0) and np.all(edge[:, 24 - 10 :] == 0) and edge[12, 12] == hm[0, 89]


def test_rotated_crop_matches_crop_and_rotates():
    rng = np.random.default_rng(2)
    hm = rng.random((3, 90, 90), dtype=np.float32)
    px, py = np.array([10, 45, 80]), np.array([20, 45, 5])
    assert np.allclose(g.rotated_crop(hm, px, py, 0.0), g.crop(hm, px, py))
    # θ = π/2: offset (u, v) samples (px − v, py + u), i.e. r[a, b] = c[24 − b, a], a clockwise quarter turn
    r = g.rotated_crop(hm, 45, 45, np.pi / 2)[0]
    c = g.crop(hm[0], 45, 45)[0]
    assert np.allclose(r[:, 1:], np.rot90(c, k=-1)[:, :-1], atol=1e-5)
    # off-grid angles interpolate between neighbours: values stay inside the image's range
    r = g.rotated_crop(hm, px, py, 0.3)
    assert r.min() >= 0.0 and r.max() <= 1.0


def test_projection_of_a_cube_counts_voxels():
    hm = np.zeros((90, 90), np.float32)
    hm[40:49, 40:49] = 0.03  # a 3 cm cube, 9×9 pixels
    p = g.projection(hm, 44, 44, 0.02, 0.0, 0.0, 0.0, RES)[0]
    # levels z + (k − 12)·res below 0.03: k ≤ 14 → 15 voxels per column over the cube; the floor (height 0)
    # is solid below 0: k ≤ 5 → 6 voxels elsewhere
    assert p[0, 12, 12] == 15 and p[0, 0, 0] == 6
    assert p.shape == (3, 24, 24) and p.max() <= 24
    # sums along y and x: level k = 14 cuts only the 9-wide cube, level k = 5 the whole floor
    assert p[1, 12, 14] == 9 and p[2, 12, 14] == 9 and p[1, 12, 5] == 24 and p[1, 12, 15] == 0
    # yaw by π/2 of a centred square cube changes nothing
    assert np.array_equal(
        g.projection(hm, 44, 44, 0.02, np.pi / 2, 0.0, 0.0, RES)[0, 0, 2:-2, 2:-2], p[0, 2:-2, 2:-2]
    )


def test_fill_holes_closes_single_voxel_hole():
    vox = np.ones((1, 24, 24, 24), bool)
    vox[0, 10, 10, 10] = False
    assert g.fill_holes(vox).all()
    lone = np.zeros((1, 24, 24, 24), bool)
    lone[0, 5, 5, 5] = True
    assert g.fill_holes(lone).sum() == 1
