"""The policy server for a robot: the client round trip, refusals, the point-cloud heightmap, ``--demo``.

Real parts: a checkpoint file, Zenoh sessions on loopback, the pybullet scene and its cameras; the ``--demo``
test compares the demo's success with ``asrse3 eval`` on the same seeds.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import torch
from conftest import ROOT, block_scene, run_cli, tiny_config

from actor.evaluate import evaluate
from actor.policy import LearnedPolicy
from actor.serve import PolicyServer
from common.act_wire import decode_serve_reply, encode_serve_request
from common.client import PolicyClient, PolicyError, in_hand_image
from common.config import TransportConfig
from common.geometry import heightmap_from_points, heuristic_z, rotated_crop
from common.masks import action_mask
from common.transition import Observation, in_hand_channels
from common.transport import open_session
from learner.agent import Agent
from learner.checkpoint import save_checkpoint

pytestmark = pytest.mark.usefixtures("keep_torch_threads")


# -- the camera point cloud → heightmap projection --------------------------------------------------------
def camera_points(world, size: int = 640, height: float = 0.8, fov: float = 30.0) -> np.ndarray:  # noqa: ANN001
    """The points (N, 3) a perspective depth camera above the workspace sees, unprojected to the world frame:
    what a calibrated robot camera delivers."""
    cfg = world.cfg
    cx, cy = sum(cfg.workspace_x) / 2, sum(cfg.workspace_y) / 2
    c = world.client
    view = p.computeViewMatrix([cx + 0.05, cy - 0.03, height], [cx, cy, 0.0], [1, 0, 0], physicsClientId=c)
    proj = p.computeProjectionMatrixFOV(fov, 1.0, 0.1, 2.0, physicsClientId=c)
    _, _, _, depth, _ = p.getCameraImage(
        size,
        size,
        view,
        proj,
        renderer=p.ER_TINY_RENDERER,
        flags=p.ER_NO_SEGMENTATION_MASK,
        physicsClientId=c,
    )
    d = np.asarray(depth, np.float64).reshape(size, size)
    inv = np.linalg.inv(np.asarray(proj).reshape(4, 4).T @ np.asarray(view).reshape(4, 4).T)
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    ndc = np.stack([(2 * u + 1) / size - 1, 1 - (2 * v + 1) / size, 2 * d - 1, np.ones_like(d)], -1)
    w = ndc.reshape(-1, 4) @ inv.T
    return w[:, :3] / w[:, 3:]


@pytest.mark.parametrize("task", ["4s", "h4"])
def test_point_cloud_heightmap_matches_the_simulator(task):
    from actor.env.env import make

    env = make(task, "xyt", seed=1)
    try:
        obs = env.reset_goal() if task == "h4" else env.reset()
        hm = heightmap_from_points(camera_points(env.world), env.cfg)
    finally:
        env.close()
    assert hm.shape == obs.heightmap.shape and hm.dtype == np.float32
    err = np.abs(hm - obs.heightmap)
    assert obs.heightmap.max() > 0.02 and hm.max() > 0.02
    assert (err < 0.002).mean() >= 0.98  # only object edges differ (the camera sees them at an angle)
    assert np.percentile(err, 99) < 0.002


def test_point_cloud_projection_conventions():
    cfg = tiny_config().env  # x in [0.35, 0.65], y in [-0.15, 0.15], 90 px: 1/300 m per pixel
    res = 0.3 / 90
    pts = np.array(
        [
            [0.35 + 0.5 * res, -0.15 + 0.5 * res, 0.05],  # pixel (0, 0), at its centre
            [0.35 + 10.9 * res, -0.15 + 3.5 * res, 0.02],  # pixel (10, 3), off centre ...
            [0.35 + 10.5 * res, -0.15 + 3.4 * res, 0.03],  # ... this one is nearer the centre: it wins
            [0.70, 0.0, 0.1],  # outside the workspace: ignored
            [0.5, 0.0, -0.01],  # below the floor: 0
            [np.nan, 0.0, 0.1],
        ]
    )
    hm = heightmap_from_points(pts, cfg)
    assert hm[0, 0] == pytest.approx(0.05) and hm[10, 3] == pytest.approx(0.03)
    assert np.count_nonzero(hm) == 2


# -- the server and its client ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    cfg = tiny_config("env.task=2s", "run.name=serve-test")
    torch.manual_seed(0)
    agent = Agent(cfg)
    path = tmp_path_factory.mktemp("serve") / "tiny.ckpt"
    return save_checkpoint(path, cfg, agent.state_dict(), {"step": 7, "version": 3})


@pytest.fixture
def served(checkpoint, port):
    server = PolicyServer(checkpoint)
    session = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=server.run, args=(stop, session, "arm", ready), daemon=True)
    thread.start()
    assert ready.wait(10)
    client = PolicyClient(f"tcp/127.0.0.1:{port}", "arm", "serve-test", timeout=10)
    yield server, client
    client.close()
    stop.set()
    thread.join(10)
    session.close()


def test_client_gets_grid_action_pose_q_and_checkpoint_identity(served, checkpoint):
    server, client = served
    local = LearnedPolicy(server.cfg, threads=None)
    local.load_state(server.policy.chain.weights(), version=3)
    hm = block_scene(np.random.default_rng(2), 1)[0]
    reply = client.act(hm)
    expected = local.act(Observation(hm, np.zeros((1, 24, 24), np.float32), False))
    np.testing.assert_array_equal(reply.action, expected.actions[0])
    px, py, th = (int(a) for a in reply.action)
    assert reply.fields == ("px", "py", "theta") and reply.primitive == "pick"
    res = 0.3 / 90
    assert reply.pose["x"] == pytest.approx(0.35 + (px + 0.5) * res)
    assert reply.pose["y"] == pytest.approx(-0.15 + (py + 0.5) * res)
    assert reply.pose["theta"] == pytest.approx(th * np.pi / 8)
    assert reply.pose["z"] == pytest.approx(heuristic_z(hm, px, py, "pick", server.cfg.env))
    assert reply.pose["phi"] == reply.pose["psi"] == 0.0
    assert reply.q_value == pytest.approx(float(expected.q_values[1][0].max()), abs=1e-6)
    assert reply.q_levels[0] == pytest.approx(float(expected.q_values[0][0].max()), abs=1e-6)
    ident = reply.checkpoint
    assert ident["file"] == checkpoint.name and ident["step"] == 7 and ident["version"] == 3
    assert ident["arch"] == server.policy.arch and ident["crc32"] > 0
    assert reply.workspace["heightmap_size"] == 90 and reply.workspace["resolution"] == pytest.approx(res)

    # holding: the place head, with the in-hand image the robot builds from the pick's heightmap
    in_hand = in_hand_image(hm, reply)
    np.testing.assert_array_equal(in_hand[0], rotated_crop(hm, px, py, th * np.pi / 8)[0])
    place = client.act(hm, holding=True, in_hand=in_hand)
    assert place.primitive == "place"
    np.testing.assert_array_equal(place.action, local.act(Observation(hm, in_hand, True)).actions[0])


@pytest.mark.parametrize("space", ["xyt", "6dof"])
def test_the_policy_server_applies_the_checkpoints_action_mask(tmp_path, space):
    """A checkpoint trained with ``agent.action_mask: objects`` is served masked: every reply equals the local
    masked chain and lies above an object, where the unmasked chain would choose off the objects."""
    sets = ("env.task=2s", "run.name=serve-test", f"env.action_space={space}")
    cfg = tiny_config(*sets, "agent.action_mask=objects")
    torch.manual_seed({"xyt": 2, "6dof": 5}[space])  # weights whose unmasked chain leaves the objects here
    ckpt = save_checkpoint(tmp_path / "masked.ckpt", cfg, Agent(cfg).state_dict(), {"step": 1, "version": 1})
    server = PolicyServer(ckpt)
    local, unmasked = LearnedPolicy(cfg, threads=None), LearnedPolicy(tiny_config(*sets), threads=None)
    for policy in (local, unmasked):
        policy.load_state(server.policy.chain.weights(), version=1)
    off = 0
    for hm in block_scene(np.random.default_rng(4), 12, blocks=1, noise=0.009):  # noise below the mask height
        reply = decode_serve_reply(server.answer(encode_serve_request(1, hm)))
        obs = Observation(hm, np.zeros((in_hand_channels(space), 24, 24), np.float32), False)
        np.testing.assert_array_equal(reply.action, local.act(obs).actions[0])
        allowed = action_mask(hm[None], cfg.agent, np.array([obs.holding]))[0]
        assert allowed[reply.action[0], reply.action[1]]
        px, py = unmasked.act(obs).actions[0][:2]
        off += not allowed[px, py]
    assert off > 0, "the scenes do not tell the masked chain from the unmasked one"


def test_malformed_requests_get_error_replies_and_the_server_carries_on(served):
    server, client = served
    hm = block_scene(np.random.default_rng(3), 1)[0]
    cases = {
        "shape": (dict(heightmap=np.zeros((64, 64), np.float32)), "shape"),
        "millimetres": (dict(heightmap=hm * 1000), "millimetres"),
        "nan": (dict(heightmap=np.where(hm > 0.05, np.nan, hm)), "NaN"),
        "no in_hand": (dict(heightmap=hm, holding=True), "in_hand"),
        "in_hand shape": (dict(heightmap=hm, holding=True, in_hand=np.zeros((3, 24, 24))), "in_hand"),
    }
    for name, (kwargs, words) in cases.items():
        with pytest.raises(PolicyError, match=words):
            client.act(**kwargs)
        assert name
    raw = client.session.get(client.key, payload=b"\x93garbage", timeout=5)
    replies = [r.ok.payload.to_bytes() for r in raw if r.ok is not None]
    assert len(replies) == 1 and b"bad_request" in replies[0]
    assert server.counters["refused"] == len(cases) + 1
    assert client.act(hm).primitive == "pick"  # still serving
    assert len(encode_serve_request(1, hm)) < 40_000


def test_demo_plays_2s_through_the_client_with_the_checkpoints_success_rate(checkpoint):
    """``asrse3 serve --demo`` plays 2s episodes through the client (a separate Zenoh session, as a robot
    would) and reports what ``asrse3 eval`` measures for the same checkpoint and seeds: successes, mean
    length and failure reasons. (A checkpoint that stacks needs minutes of pretraining on this CPU; this one
    is untrained, so the rates agree at what it does, which is failing the same way.)"""
    demo = run_cli(
        "serve", "--checkpoint", str(checkpoint), "--demo", "--episodes", "4", "--json", timeout=300
    )
    assert demo.returncode == 0, demo.stderr[-2000:]
    lines = demo.stdout.strip().splitlines()
    summary = json.loads(lines[-1])
    assert sum(line.startswith("episode ") for line in lines) == 4
    assert "success" in lines[-2] and "through the policy server" in lines[-2]
    reference = evaluate(None, checkpoint, episodes=4, workers=1, seed=0)
    assert summary["episodes"] == 4 and summary["task"] == "2s"
    assert summary["successes"] == reference["successes"]
    assert summary["success_rate"] == reference["success_rate"]
    assert summary["mean_length"] == pytest.approx(reference["mean_length"])
    assert summary["failures"] == reference["failures"]
    assert summary["checkpoint"]["step"] == 7 and summary["latency_ms_p50"] > 0


def test_the_robot_client_imports_without_torch_or_pybullet():
    code = (
        "import sys, common.client, common.geometry; print(sorted({'torch', 'pybullet'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
