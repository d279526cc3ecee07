"""The C4-equivariant q1 (``model.q1_symmetry: c4``, learner/c4_unet.py): a quarter turn of the heightmap turns
both Q-maps with it for any weights, in turned pybullet worlds too; the plain q1 does not; same work per update
as the plain net with a quarter of the weights; it trains, checkpoints under its own architecture hash."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_config
from test_augment import _scene
from torch.utils.flop_counter import FlopCounterMode

from common.config import ConfigError
from learner.agent import Agent
from learner.algorithms import arch_hash
from learner.c4_unet import C4Conv
from learner.networks import build_networks, parameter_count


def _nets(symmetry: str, *sets: str):
    torch.manual_seed(0)
    return build_networks(tiny_config(f"model.q1_symmetry={symmetry}", "model.width=0.25", *sets)).eval()


def _q1(nets, heightmap: torch.Tensor) -> torch.Tensor:
    """Both Q-maps (B, 2, 90, 90) of ``heightmap`` (B, 90, 90) with one fixed in-hand image for every row."""
    in_hand = torch.rand(1, 1, 24, 24, generator=torch.Generator().manual_seed(1)).expand(
        len(heightmap), -1, -1, -1
    )
    with torch.no_grad():
        q, _ = nets.q1(heightmap, in_hand)
    return q.view(-1, 2, 90, 90)


def test_a_c4_conv_turns_its_output_and_shifts_its_fields():
    torch.manual_seed(0)
    conv = C4Conv(3, 2, 3, trivial_in=2, bias=True)
    x = torch.randn(1, 3 * 4 + 2, 12, 12)
    turned = torch.cat([torch.rot90(x[:, :12], 1, (-2, -1)).view(1, 3, 4, 12, 12).roll(1, 2).flatten(1, 2),
                        torch.rot90(x[:, 12:], 1, (-2, -1))], dim=1)  # fmt: skip
    out, out_turned = conv(x), conv(turned)
    expected = torch.rot90(out, 1, (-2, -1)).view(1, 2, 4, 12, 12).roll(1, 2).flatten(1, 2)
    assert torch.allclose(out_turned, expected, atol=1e-5)


@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("channels_last", [False, True])
def test_turning_the_heightmap_turns_both_q_maps(k, channels_last):
    hm = torch.rand(2, 90, 90) * 0.1
    c4, plain = _nets("c4"), _nets("none")
    if channels_last:  # the learner's layout
        c4, plain = c4.use_channels_last(), plain.use_channels_last()
    for nets, equivariant in ((c4, True), (plain, False)):
        q, q_turned = _q1(nets, hm), _q1(nets, torch.rot90(hm, k, (-2, -1)))
        gap = (q_turned - torch.rot90(q, k, (-2, -1))).abs().max() / q.abs().max()
        assert (gap < 1e-5) if equivariant else (gap > 1e-2), (k, float(gap))


def test_in_a_turned_pybullet_world_the_q_map_turns_with_it():
    """The 2s scene built turned by a quarter turn (test_augment's worlds): its Q-map is the first's turned."""
    (env0, obs0), (env1, obs1) = _scene(0), _scene(1)
    env0.close(), env1.close()
    hm = torch.from_numpy(np.stack([obs0.heightmap, obs1.heightmap]))
    for symmetry, bound in (("c4", 1e-4), ("none", None)):
        q = _q1(_nets(symmetry), hm)
        gap = float((q[1] - torch.rot90(q[0], 1, (-2, -1))).abs().max() / q.abs().max())
        if bound is not None:
            assert gap < bound, gap  # the two worlds' heightmaps differ by 2e-7 m, not by a turn
        else:
            assert gap > 1e-2, gap


def test_the_same_work_per_update_with_a_quarter_of_the_weights():
    counts = {}
    for symmetry in ("none", "c4"):
        nets = _nets(symmetry)
        with FlopCounterMode(display=False) as flops:
            q, e = nets.q1(torch.rand(4, 90, 90), torch.rand(4, 1, 24, 24))
            (q.sum() + e.sum()).backward()
        counts[symmetry] = (flops.get_total_flops(), parameter_count(nets.nets[0]))
    (f_plain, p_plain), (f_c4, p_c4) = counts["none"], counts["c4"]
    assert 0.9 < f_c4 / f_plain < 1.1, counts
    assert p_c4 < 0.35 * p_plain, counts


def test_it_trains_and_has_its_own_architecture_hash():
    cfg = tiny_config("model.q1_symmetry=c4", "learner.lr=0.001", "learner.target_update=1000")
    assert arch_hash(cfg) != arch_hash(tiny_config())
    assert arch_hash(tiny_config("model.q1_symmetry=none")) == arch_hash(tiny_config())
    from test_agent import make_batch

    torch.manual_seed(0)
    agent = Agent(cfg)
    batch = make_batch(cfg, 4, np.random.default_rng(5))
    first = agent.update(batch)["loss"]
    for _ in range(10):
        last = agent.update(batch)["loss"]
    assert np.isfinite(last) and last < 0.75 * first


@pytest.mark.parametrize(
    "override", ["model.architecture=fcn", "agent.algorithm=ddpg", "model.q1_symmetry=d4"]
)
def test_configs_without_a_c4_q1_are_refused(override):
    sets = [] if override.startswith("model.q1") else ["model.q1_symmetry=c4"]
    with pytest.raises(ConfigError, match="q1_symmetry"):
        tiny_config(*sets, override)


def test_channels_last_reaches_every_layer():
    """The learner's fast layout (2.5x the default here) must survive the stem's one-channel input."""
    nets, layouts = _nets("c4").use_channels_last(), []
    for m in nets.nets[0].modules():
        if isinstance(m, C4Conv):
            m.register_forward_hook(lambda _m, _i, out: layouts.append(out.is_contiguous(memory_format=torch.channels_last)))  # fmt: skip
    _q1(nets, torch.rand(2, 90, 90))
    assert layouts and all(layouts), layouts
