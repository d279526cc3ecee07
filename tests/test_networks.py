"""Network shapes, the reference parameter counts, init, the FCN rotations and the architecture hash."""

import pytest
import torch

from common.config import load_config
from learner.algorithms import arch_hash
from learner.networks import (
    PAD_SIZE,
    QNetworks,
    build_networks,
    net_spec,
    parameter_count,
    rotation_grids,
)


def cfg_of(*overrides):
    return load_config(None, list(overrides))


def meta_networks(*overrides) -> QNetworks:
    with torch.device("meta"):
        return build_networks(cfg_of(*overrides))


def test_paper_parameter_counts():
    xyt = meta_networks("model.size=paper", "env.action_space=xyt")
    assert parameter_count(xyt.nets[0]) == 9_861_506
    assert parameter_count(xyt.nets[1]) == 33_942_096
    six = meta_networks("model.size=paper", "env.action_space=6dof")
    assert parameter_count(six.nets[0]) == 9_862_658
    assert round(parameter_count(six) / 1e6, 1) == 145.7
    assert round(parameter_count(xyt) / 1e6, 1) == 43.8
    assert parameter_count(meta_networks("model.architecture=fcn")) == 9_861_506


def test_compact_heads_are_small():
    six = meta_networks("model.size=compact", "env.action_space=6dof")
    assert all(parameter_count(head) < 1_000_000 for head in six.nets[1:])
    narrow = meta_networks("model.size=compact", "env.action_space=6dof", "model.width=0.25")
    assert parameter_count(narrow) < parameter_count(six) / 10


@pytest.mark.parametrize("space", ["xyt", "6dof"])
@pytest.mark.parametrize("size", ["paper", "compact"])
def test_asrse3_shapes(space, size):
    torch.manual_seed(0)
    nets = build_networks(cfg_of(f"env.action_space={space}", f"model.size={size}", "model.width=0.125"))
    c_h = 1 if space == "xyt" else 3
    q1, e = nets.q1(torch.rand(3, 90, 90), torch.rand(3, c_h, 24, 24))
    assert q1.shape == (3, 2, 8100) and q1.dtype == torch.float32
    assert e.shape == (3, 32, 8, 8)
    levels = (8,) if space == "xyt" else (8, 16, 7, 7)
    for level, (n, c) in enumerate(zip(levels, nets.spec.head_image_channels, strict=True), start=2):
        q = nets.head(level, torch.rand(3, c + c_h, 24, 24), e)
        assert q.shape == (3, 2, n)


def test_heads_stay_fp32_under_bf16_autocast():
    nets = build_networks(cfg_of("model.width=0.125")).use_channels_last()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q1, e = nets.q1(torch.rand(2, 90, 90), torch.rand(2, 1, 24, 24))
        q2 = nets.head(2, torch.rand(2, 2, 24, 24), e)
    assert q1.dtype == torch.float32 and q2.dtype == torch.float32 and e.dtype == torch.bfloat16


def test_xavier_normal_conv_init():
    torch.manual_seed(0)
    nets = build_networks(cfg_of("model.size=compact"))
    w = nets.nets[0].down[3].conv2.weight  # 512×512×3×3
    fan = 512 * 9
    assert w.std().item() == pytest.approx((2.0 / (2 * fan)) ** 0.5, rel=0.02)


def test_rotation_grid_convention():
    """Output offset (u, v) reads input at centre + Rz(θ)·(u, v): for θ = π/2 that is (−v, u)."""
    img = torch.zeros(1, 1, PAD_SIZE, PAD_SIZE)
    img[0, 0, 60, 64] = 1.0  # offset (−3.5, 0.5) from the centre 63.5
    out = torch.nn.functional.grid_sample(
        img, rotation_grids(torch.tensor([torch.pi / 2]), PAD_SIZE), align_corners=False
    )
    assert out[0, 0, 64, 67].item() == pytest.approx(1.0, abs=1e-4)  # offset (0.5, 3.5)
    assert out.sum().item() == pytest.approx(1.0, abs=1e-4)


def test_fcn_shapes_and_identity_copy():
    torch.manual_seed(0)
    nets = build_networks(cfg_of("model.architecture=fcn", "model.width=0.125"))
    hm, ih = torch.rand(2, 90, 90), torch.rand(2, 1, 24, 24)
    q, _ = nets.q1(hm, ih)
    assert q.shape == (2, 2, 8 * 8100)
    plain, _ = nets.nets[0].unet(nets.pad(hm), ih)
    torch.testing.assert_close(
        q.view(2, 2, 8, 8100)[:, :, 0], nets.unpad(plain).flatten(2), atol=1e-5, rtol=1e-5
    )
    assert not torch.allclose(q.view(2, 2, 8, 8100)[:, :, 0], q.view(2, 2, 8, 8100)[:, :, 4])


def test_arch_hash_is_stable_and_discriminating():
    base = arch_hash(cfg_of())
    assert base == arch_hash(cfg_of("agent.algorithm=dqn", "learner.lr=0.1"))
    assert len(base) == 16
    others = {
        arch_hash(cfg_of(o))
        for o in ("model.width=0.5", "model.size=paper", "env.action_space=6dof", "model.architecture=fcn")
    }
    assert base not in others and len(others) == 4


def test_net_spec_rejects_bad_model_config():
    cfg = cfg_of()
    cfg.model.width = -1.0
    with pytest.raises(ValueError, match="model.width"):
        net_spec(cfg)
