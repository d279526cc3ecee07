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
    side = 8 if size == "paper" else 6  # compact: the 96 canvas pools to 6×6
    assert e.shape == (3, 32, side, side)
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


def test_canvas_defaults_and_refusals():
    assert net_spec(cfg_of()).canvas == 96  # compact: the smallest multiple of 16 holding 90
    assert net_spec(cfg_of("model.size=paper")).canvas == PAD_SIZE
    assert net_spec(cfg_of("model.architecture=fcn")).canvas == PAD_SIZE  # it rotates the heightmap
    assert net_spec(cfg_of("model.canvas=112")).canvas == 112
    for bad in ("model.canvas=100", "model.canvas=80"):
        with pytest.raises(ValueError, match="model.canvas"):
            net_spec(cfg_of(bad))
    for other in ("model.size=paper", "model.architecture=fcn"):
        with pytest.raises(ValueError, match="model.canvas 96"):
            net_spec(cfg_of(other, "model.canvas=96"))


def test_canvas_128_keeps_the_hash_strings_and_others_change_it():
    # the strings arch_hash gave before model.canvas existed: checkpoints and weights made then stay valid
    assert arch_hash(cfg_of("model.canvas=128")) == "f6a1facff2ece7b5"
    assert arch_hash(cfg_of("model.size=paper")) == "fae57d94ee39e245"
    assert arch_hash(cfg_of("model.architecture=fcn")) == "88964cc4c94a05d9"
    assert arch_hash(cfg_of("model.width=0.25", "model.canvas=128")) == "deba6a8cee0b2826"
    hashes = {arch_hash(cfg_of(f"model.canvas={c}")) for c in (96, 112, 128)}
    assert len(hashes) == 3 and arch_hash(cfg_of()) == arch_hash(cfg_of("model.canvas=96"))


def _pixel_identity(nets: QNetworks) -> QNetworks:
    """Zero every weight but one path, stem conv → stem block → up_last shortcut → heads, each passing
    channel 0 through: both Q maps are then the heightmap itself, pixel for pixel."""
    unet = nets.nets[0]
    with torch.no_grad():
        for p in unet.parameters():
            p.zero_()
        unet.stem[0].weight[0, 0, 1, 1] = 1.0
        unet.up_last.shortcut.weight[0, 0] = 1.0  # channel 0 of the skip (the cat is [skip, up])
        unet.heads.layer.weight[:, 0] = 1.0
    return nets


@pytest.mark.parametrize("canvas", [96, 112, 128])
def test_q_map_pixels_are_the_action_grid_on_every_canvas(canvas):
    """With q1 made the identity on pixels, Q(px, py) is the heightmap at (px, py): the canvas is cropped
    back exactly onto the 90×90 action grid (flat index px·90 + py), and the argmax is the raised pixel."""
    torch.manual_seed(0)
    nets = _pixel_identity(build_networks(cfg_of("model.width=0.125", f"model.canvas={canvas}")))
    hm = torch.rand(2, 90, 90) * 0.01
    hm[0, 3, 87], hm[1, 88, 1] = 1.0, 1.0  # near the borders, where a shifted crop would miss
    q, e = nets.q1(hm, torch.rand(2, 1, 24, 24))
    assert q.shape == (2, 2, 8100) and e.shape[-1] == canvas // 16
    torch.testing.assert_close(q, hm.flatten(1)[:, None].expand(2, 2, 8100), rtol=0, atol=1e-6)
    assert q[:, 0].argmax(dim=1).tolist() == [3 * 90 + 87, 88 * 90 + 1]


def test_small_canvas_shapes_and_heads():
    torch.manual_seed(0)
    nets = build_networks(cfg_of("env.action_space=6dof", "model.width=0.125", "model.canvas=112"))
    q1, e = nets.q1(torch.rand(3, 90, 90), torch.rand(3, 3, 24, 24))
    assert q1.shape == (3, 2, 8100) and e.shape == (3, 32, 7, 7)
    for level, (n, c) in enumerate(zip((8, 16, 7, 7), nets.spec.head_image_channels, strict=True), start=2):
        assert nets.head(level, torch.rand(3, c + 3, 24, 24), e).shape == (3, 2, n)


def test_a_checkpoint_of_another_canvas_is_refused_naming_both(tmp_path):
    from learner.algorithms import make_agent
    from learner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    old = cfg_of("model.width=0.0625", "model.canvas=128")
    path = save_checkpoint(tmp_path / "old.ckpt", old, make_agent(old).state_dict(), {"step": 0})
    assert load_checkpoint(path, old).arch == arch_hash(old)
    with pytest.raises(CheckpointError, match=r"canvas=128\) but this config builds .*canvas=96\)"):
        load_checkpoint(path, cfg_of("model.width=0.0625"))
