"""The construction objects of docs/environment.md §3, built procedurally in one pybullet client.

Every object is a single-link multibody whose body frame sits at the centre of its bounding box, so
``half_extents`` are the box half sizes in that frame and an object's "centre" is its base position. The
centre of mass is put there too (pybullet reports base poses of the inertial frame), which for the prisms
is h/6 above their true centroid: a small simplification of their tipping. Sizes
are multiples of the 5 cm reference block scaled by ``EnvConfig.block_scale`` (0.6: a 3 cm cube).

Canonical orientations (body frame):
- cube: 1 × 1 × 1 blocks; brick: 1 × 3 × 1 (long axis = body y).
- triangle: a prism with its ridge along body x (length 1 block), base 1.3 blocks along body y, height 1.
- roof: the same prism with a 2.8-block base along body y.
- random: a convex-decomposed mesh ``random_urdfs/NNN/NNN.obj`` of pybullet_data, scaled
  (0.01·s, 0.01·s, 0.01·s·z_scale), s = block_scale.
- random_brick: a box ``size = (length, width, height)`` with the length along body y, like the brick.

The gripper's jaws close along its y axis (actor/env/gripper.py), which at θ = 0 is the world y axis;
``grasp_yaw`` gives the θ that closes them across an object's narrow horizontal side.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data

from common.config import EnvConfig

KINDS = ("cube", "brick", "triangle", "roof", "random", "random_brick")
MESH_IDS = (2, 5, 27, 32, 66, 75, 83, 116, 118, 131, 137, 142, 143, 149, 154, 176, 187, 199, 200)
REFERENCE_BLOCK = 0.05  # m, the reference cube edge before block_scale
HULL_MARGIN = 0.001  # m, bullet's collision margin around convex hulls
PARAMS = {"random": {"mesh_id", "height", "z_scale", "scale"}, "random_brick": {"size"}}
RANDOM_BRICK_LOW = (0.075, 0.025, 0.02)  # (length, width, height) m
RANDOM_BRICK_HIGH = (0.105, 0.035, 0.035)
COLORS = {
    "cube": (0.85, 0.33, 0.25, 1.0),
    "brick": (0.25, 0.45, 0.85, 1.0),
    "triangle": (0.95, 0.75, 0.2, 1.0),
    "roof": (0.3, 0.7, 0.35, 1.0),
    "random": (0.6, 0.4, 0.75, 1.0),
    "random_brick": (0.2, 0.65, 0.7, 1.0),
}


@dataclass
class SimObject:
    """One object in the world: its pybullet body id, kind and bounding half sizes in the body frame."""

    body: int
    kind: str
    half_extents: tuple[float, float, float]


def mesh_path(mesh_id: int) -> str:
    """Path of a random-shape mesh in the installed pybullet_data."""
    name = f"{int(mesh_id):03d}"
    return os.path.join(pybullet_data.getDataPath(), "random_urdfs", name, f"{name}.obj")


_MESH_BOUNDS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def mesh_bounds(mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) vertex coordinates of a random-shape mesh, unscaled (read once, cached)."""
    if mesh_id not in _MESH_BOUNDS:
        with open(mesh_path(mesh_id)) as f:
            verts = np.array([line.split()[1:4] for line in f if line.startswith("v ")], dtype=np.float64)
        _MESH_BOUNDS[mesh_id] = (verts.min(axis=0), verts.max(axis=0))
    return _MESH_BOUNDS[mesh_id]


# Vertex order of _prism_vertices: 0-2 the triangle at x = −ridge/2, 3-5 the one at +ridge/2
# (each: base left, base right, apex); faces wound counter-clockwise seen from outside.
PRISM_FACES = [0, 2, 1, 3, 4, 5, 0, 1, 4, 0, 4, 3, 1, 2, 5, 1, 5, 4, 2, 0, 3, 2, 3, 5]


def _prism_vertices(ridge: float, base: float, height: float, inset: float = 0.0) -> list[list[float]]:
    """Triangular prism centred on its bounding box: ridge along x, base along y, apex up; every face moved
    inwards by ``inset`` (the collision margin bullet adds around convex hulls)."""
    hx, hy, hz = ridge / 2 - inset, base / 2, height / 2
    r = base * height / (hy + np.hypot(hy, height))  # inradius of the cross-section
    k, cz = (r - inset) / r, -hz + r  # shrink the triangle about its incentre
    tri = [(k * y, cz + k * (z - cz)) for y, z in ((-hy, -hz), (hy, -hz), (0.0, hz))]
    return [[x, y, z] for x in (-hx, hx) for y, z in tri]


def _shape(
    client: int, kind: str, cfg: EnvConfig, rng: np.random.Generator, params: dict
) -> tuple[int, int, tuple[float, float, float]]:
    """Collision and visual shape ids (−1: drawn from the collision shape) and half extents of one object."""
    unit = REFERENCE_BLOCK * cfg.block_scale
    if kind in ("cube", "brick", "random_brick"):
        if kind == "random_brick":
            size = params["size"] if "size" in params else rng.uniform(RANDOM_BRICK_LOW, RANDOM_BRICK_HIGH)
            if len(size) != 3 or min(size) <= 0:
                raise ValueError(f"spawn_object: random_brick 'size' must be 3 positive lengths, got {size}")
            length, width, height = (float(v) for v in size)
            half = (width / 2, length / 2, height / 2)
        else:
            half = (unit / 2, 1.5 * unit, unit / 2) if kind == "brick" else (unit / 2,) * 3
        return p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client), -1, half
    if kind in ("triangle", "roof"):
        base = (1.3 if kind == "triangle" else 2.8) * unit
        hull = _prism_vertices(unit, base, unit, inset=HULL_MARGIN)
        shape = p.createCollisionShape(p.GEOM_MESH, vertices=hull, physicsClientId=client)
        # A convex hull from vertices gets no visual; the renderers need explicit triangles.
        visual = p.createVisualShape(
            p.GEOM_MESH,
            vertices=_prism_vertices(unit, base, unit),
            indices=PRISM_FACES,
            rgbaColor=COLORS[kind],
            physicsClientId=client,
        )
        return shape, visual, (unit / 2, base / 2, unit / 2)
    if kind == "random":
        mesh_id = int(params["mesh_id"]) if "mesh_id" in params else int(rng.choice(MESH_IDS))
        if mesh_id not in MESH_IDS:
            raise ValueError(f"spawn_object: params 'mesh_id' must be one of {MESH_IDS}, got {mesh_id}")
        lo, hi = mesh_bounds(mesh_id)
        s = 0.01 * float(params.get("scale", cfg.block_scale))
        if params.get("height") is not None:
            z_scale = float(params["height"]) / ((hi[2] - lo[2]) * s)
        else:
            z_scale = float(params.get("z_scale", 1.0))
        if z_scale <= 0:
            raise ValueError(f"spawn_object: random z_scale must be positive, got {z_scale}")
        scale = np.array([s, s, s * z_scale])
        centre = (lo + hi) / 2 * scale
        shape = p.createCollisionShape(
            p.GEOM_MESH,
            fileName=mesh_path(mesh_id),
            meshScale=scale.tolist(),
            collisionFramePosition=(-centre).tolist(),
            physicsClientId=client,
        )
        half = tuple(float(v) for v in (hi - lo) / 2 * scale)
        return shape, -1, half
    raise ValueError(f"spawn_object: kind must be one of {KINDS}, got {kind!r}")


def spawn_object(
    client: int, kind: str, pos, quat, rng: np.random.Generator, cfg: EnvConfig, **params
) -> SimObject:
    """Create one object at ``pos``/``quat`` (xyzw).

    params: random → ``mesh_id`` (default: drawn from ``rng``), and ``height`` (m, total) or ``z_scale``
    (default 1); random_brick → ``size`` = (length, width, height) m (default: drawn from ``rng`` in the
    ranges of docs/environment.md §3). Other kinds take none.
    """
    unknown = set(params) - PARAMS.get(kind, set())
    if unknown:
        raise ValueError(
            f"spawn_object: kind {kind!r} takes params {sorted(PARAMS.get(kind, ()))}, got {sorted(unknown)}"
        )
    shape, visual, half = _shape(client, kind, cfg, rng, params)
    body = p.createMultiBody(
        baseMass=cfg.object_mass,
        baseCollisionShapeIndex=shape,
        baseVisualShapeIndex=visual,
        basePosition=list(pos),
        baseOrientation=list(quat),
        physicsClientId=client,
    )
    p.changeDynamics(
        body, -1, lateralFriction=cfg.friction, restitution=0.0, rollingFriction=0.0, physicsClientId=client
    )
    p.changeVisualShape(body, -1, rgbaColor=COLORS[kind], physicsClientId=client)
    return SimObject(body=body, kind=kind, half_extents=half)


def object_pose(client: int, obj: SimObject) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) of the bounding-box centre and orientation quaternion (4,) xyzw of an object."""
    pos, quat = p.getBasePositionAndOrientation(obj.body, physicsClientId=client)
    return np.asarray(pos, dtype=np.float64), np.asarray(quat, dtype=np.float64)


def object_yaw(client: int, obj: SimObject) -> float:
    """Heading of the body x axis in the world x-y plane."""
    _, quat = p.getBasePositionAndOrientation(obj.body, physicsClientId=client)
    r = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def grasp_yaw(client: int, obj: SimObject) -> float:
    """The gripper θ in [0, π) that closes the jaws (gripper y axis) across the object's narrow side.

    Jaws close along world y at θ = 0, so an object whose narrow side is body x (brick, roof, triangle,
    random brick, cube) is grasped at θ = yaw + π/2; one whose narrow side is body y at θ = yaw.
    """
    yaw = object_yaw(client, obj)
    hx, hy, _ = obj.half_extents
    theta = yaw + np.pi / 2 if hx <= hy else yaw
    return float(np.mod(theta, np.pi))
