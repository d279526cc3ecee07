"""Action grids of docs/method.md §1: index <-> pose round trips, circular θ snapping, pixel centres, validation."""

import numpy as np
import pytest

from common.actions import ActionGrid, Pose


def test_grid_values():
    g = ActionGrid("6dof")
    assert g.sizes == (90, 90, 8, 16, 7, 7) and g.levels == (8100, 8, 16, 7, 7)
    assert (
        np.isclose(g.thetas[-1], 7 * np.pi / 8) and np.isclose(g.zs[0], 0.02) and np.isclose(g.zs[-1], 0.12)
    )
    assert np.isclose(g.phis[0], -np.pi / 6) and ActionGrid("xyt").levels == (8100, 8)


def test_pixel_centres():
    g = ActionGrid("xyt")
    x, y = g.pixel_to_xy(0, 89)
    assert np.isclose(x, 0.35 + 0.5 / 300) and np.isclose(y, 0.15 - 0.5 / 300)
    assert tuple(int(v) for v in g.xy_to_pixel(x, y)) == (0, 89)
    px, py = g.xy_to_pixel(np.array([0.0, 1.0]), np.array([-1.0, 0.0]))
    assert px.tolist() == [0, 89] and py.tolist() == [0, 45]


def test_theta_snaps_circularly():
    g = ActionGrid("xyt")
    assert g.snap_theta(np.pi - 0.01) == 0  # θ ≈ π is the same grasp as θ = 0
    assert g.snap_theta(-np.pi / 8) == 7
    assert g.snap_theta(3 * np.pi / 8 + np.pi) == 3
    assert g.snap_theta(np.pi / 16 - 1e-6) == 0 and g.snap_theta(np.pi / 16 + 1e-6) == 1


def test_a_fine_theta_grid_keeps_the_range_and_the_circular_snap():
    """``env.theta_bins`` (the DDPG preset's 180): 1° steps over [0, π), the same conventions as 8 bins."""
    g = ActionGrid("xyt", theta_bins=180)
    assert g.sizes == (90, 90, 180) and g.levels == (8100, 180)
    assert np.isclose(g.thetas[1], np.pi / 180) and np.isclose(g.thetas[-1], 179 * np.pi / 180)
    np.testing.assert_allclose(ActionGrid("xyt").thetas, np.linspace(0.0, 7 * np.pi / 8, 8))
    assert g.snap_theta(np.radians(37.4)) == 37 and g.snap_theta(np.pi - 0.001) == 0
    assert g.snap_theta(np.radians(-2.0)) == 178
    with pytest.raises(ValueError, match="theta_bins"):
        ActionGrid("xyt", theta_bins=1)


@pytest.mark.parametrize(("space", "bins"), [("xyt", 8), ("6dof", 8), ("xyt", 180)])
def test_round_trip_every_index(space, bins):
    g = ActionGrid(space, theta_bins=bins)
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = np.array([rng.integers(n) for n in g.sizes])
        pose = g.to_pose(a, z=0.05)
        assert np.array_equal(g.from_pose(pose), a)


def test_from_pose_snaps_off_grid_pose():
    g = ActionGrid("6dof")
    a = g.from_pose(Pose(0.5, 0.0, 0.075, theta=np.pi + 0.3, phi=0.3, psi=-0.6))
    assert a.tolist() == [45, 45, 1, 8, 5, 0]


@pytest.mark.parametrize(
    ("action", "needle"),
    [
        ([90, 0, 0], "px"),
        ([0, -1, 0], "py"),
        ([0, 0, 8], "theta"),
        ([0, 0], "3 indices"),
        ([0.5, 0, 0], "px"),
        ([[1, 2, 3]], "shape"),
        (["a", 0, 0], "integers"),
    ],
)
def test_validation_names_the_field(action, needle):
    with pytest.raises(ValueError, match=needle):
        ActionGrid("xyt").validate(action)


def test_6dof_validation_fields():
    with pytest.raises(ValueError, match="'z'"):
        ActionGrid("6dof").validate([0, 0, 0, 16, 0, 0])
    with pytest.raises(ValueError, match="'psi'"):
        ActionGrid("6dof").validate([0, 0, 0, 0, 0, 7])
    with pytest.raises(ValueError, match="action_space"):
        ActionGrid("se2")
