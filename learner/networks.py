"""The Q networks of docs/method.md §2: the q1 residual U-Net with in-hand fusion, the q2..q5 heads, the FCN baseline.

Importable by the actor without the training service (docs/design.md §2). ``build_networks(cfg)`` is the factory;
``qnet_arch(cfg)`` names the Q networks' architecture in the weights wire format so an actor can refuse foreign weights.

Reference ("paper") sizes reproduce the authors' parameter counts exactly: q1 9,861,506 (C_h = 1) /
9,862,658 (C_h = 3), q2 of x-y-θ 33,942,096. ``compact`` heads pool globally instead of flattening (< 1 M
parameters each); ``width`` scales every channel count (tests, CPU runs).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from common.actions import grid_from_config
from common.config import Config
from common.transition import in_hand_channels
from learner.c4_unet import C4Conv, C4UNetQ1

PAD_SIZE = 128  # the paper's q1 canvas: the heightmap is zero-padded to 128×128 (paper appendix A)
CANVAS_STEP = 16  # q1 pools four times by 2: a canvas side is a multiple of 16
ARCH_VERSION = 1  # bump when a change below alters the weights' meaning


@dataclass(frozen=True)
class NetSpec:
    """Everything that determines the networks' parameter layout (hashed by ``qnet_arch``)."""

    architecture: str  # "asrse3" or "fcn"
    action_space: str  # "xyt" or "6dof"
    size: str  # "paper" or "compact"
    width: float
    in_hand_channels: int
    heightmap_size: int
    levels: tuple[int, ...]  # partial-action sizes a1..a_n (FCN: one level of 8·H·W)
    xyt_crop_scale: float  # input scaling of the x-y-θ q2 image; weights trained with another are wrong
    version: int = ARCH_VERSION
    canvas: int = PAD_SIZE  # side of q1's zero-padded canvas (``model.canvas``; hashed only when not 128)
    q1_symmetry: str = "none"  # "c4": learner/c4_unet.py (``model.q1_symmetry``; hashed only when set)

    @property
    def head_image_channels(self) -> tuple[int, ...]:
        """Channels of the f2..f_n images: crops have 1, projections 3."""
        return (1,) if self.action_space == "xyt" else (1, 1, 3, 3)


def net_spec(cfg: Config) -> NetSpec:
    grid = grid_from_config(cfg.env)
    levels = grid.levels
    if cfg.model.architecture == "fcn":
        if cfg.env.action_space != "xyt":
            raise ValueError("model.architecture 'fcn' supports only env.action_space 'xyt'")
        levels = (8 * levels[0],)
    if cfg.model.size not in ("paper", "compact"):
        raise ValueError(f"model.size must be 'paper' or 'compact', got {cfg.model.size!r}")
    if cfg.model.width <= 0:
        raise ValueError(f"model.width must be positive, got {cfg.model.width}")
    return NetSpec(
        canvas=q1_canvas(cfg),
        q1_symmetry=cfg.model.q1_symmetry,
        architecture=cfg.model.architecture,
        action_space=cfg.env.action_space,
        size=cfg.model.size,
        width=float(cfg.model.width),
        in_hand_channels=in_hand_channels(cfg.env.action_space),
        xyt_crop_scale=float(cfg.model.xyt_crop_scale) if cfg.env.action_space == "xyt" else 1.0,
        heightmap_size=cfg.env.heightmap_size,
        levels=tuple(int(n) for n in levels),
    )


def q1_canvas(cfg: Config) -> int:
    """q1's canvas side: ``model.canvas``, or for 0 the paper's 128 (size paper, and the FCN, whose rotated
    heightmap needs the 128 square's corners) and for the compact ASRSE3 net the smallest multiple of 16
    holding the heightmap (96 for 90: 0.56× the convolution work of 128, measured to learn as well)."""
    side, hm = cfg.model.canvas, cfg.env.heightmap_size
    if side == 0:
        if cfg.model.size == "paper" or cfg.model.architecture == "fcn":
            return PAD_SIZE
        return -(-hm // CANVAS_STEP) * CANVAS_STEP
    if side < hm or side % CANVAS_STEP:
        raise ValueError(
            f"model.canvas must be 0 or a multiple of {CANVAS_STEP} of at least env.heightmap_size ({hm}), "
            f"got {side}"
        )
    if side != PAD_SIZE and (cfg.model.size == "paper" or cfg.model.architecture == "fcn"):
        raise ValueError(
            f"model.canvas {side}: size paper (heads flatten the 8×8 bottleneck) and the FCN (rotations) need "
            f"{PAD_SIZE}; set model.canvas=0 or {PAD_SIZE}"
        )
    return side


def qnet_arch(cfg: Config) -> str:
    """A stable 16-hex-digit hash of the Q networks' config (architecture, size, width, action space, C_h,
    canvas); ``learner.algorithms.arch_hash`` is the hash of whichever algorithm ``cfg`` runs. The 128 canvas
    hashes as before the canvas existed, so those hashes and checkpoints stay valid."""
    spec = asdict(net_spec(cfg))
    if spec["canvas"] == PAD_SIZE:
        del spec["canvas"]
    if spec["q1_symmetry"] == "none":
        del spec["q1_symmetry"]
    blob = json.dumps(spec, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _ch(base: int, width: float) -> int:
    return max(1, int(round(base * width)))


def _conv3(cin: int, cout: int, bias: bool = False, padding: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=padding, bias=bias)


class ResBlock(nn.Module):
    """conv3×3 → ReLU → conv3×3 + shortcut (identity or 1×1 conv) → ReLU; no biases, no batch norm."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = _conv3(cin, cout)
        self.conv2 = _conv3(cout, cout)
        self.shortcut = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(F.relu(self.conv1(x))) + self.shortcut(x))


class ImageEncoder(nn.Module):
    """The in-hand-style encoder: (C, 24, 24) → (256·w, 8, 8) with three valid 3×3 convs and one max-pool."""

    def __init__(self, cin: int, width: float) -> None:
        super().__init__()
        c1, c2, c3 = _ch(64, width), _ch(128, width), _ch(256, width)
        self.body = nn.Sequential(
            _conv3(cin, c1, bias=True, padding=0),
            nn.ReLU(),
            _conv3(c1, c2, bias=True, padding=0),
            nn.ReLU(),
            nn.MaxPool2d(2),
            _conv3(c2, c3, bias=True, padding=0),
            nn.ReLU(),
        )
        self.out_channels = c3

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class FP32Head(nn.Module):
    """Runs the wrapped output layer outside autocast, so Q-values keep fp32 resolution for argmax/margins."""

    def __init__(self, layer: nn.Module) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return self.layer(x.float())


class UNetQ1(nn.Module):
    """q1: residual U-Net over the padded heightmap with the in-hand image fused at the bottleneck.

    ``forward(heightmap (B,1,C,C), in_hand (B,C_h,24,24))`` → (Q-map (B,2,C,C) [pick, place], e(s)
    (B,256·w,C/16,C/16)) for a canvas side C (128: the paper's 8×8 bottleneck; on a smaller canvas the 8×8
    in-hand features are average-pooled to the bottleneck's size). e(s) is not detached: q2..q5 losses train
    this encoder too (as in the reference).
    """

    def __init__(self, in_hand_channels: int, width: float) -> None:
        super().__init__()
        c = [_ch(k, width) for k in (32, 64, 128, 256, 512)]
        self.stem = nn.Sequential(_conv3(1, c[0], bias=True), nn.ReLU(), ResBlock(c[0], c[0]))
        self.down = nn.ModuleList(ResBlock(c[i], c[i + 1]) for i in range(4))
        self.bottleneck = nn.Conv2d(c[4], c[3], 1, bias=False)
        self.in_hand = ImageEncoder(in_hand_channels, width)
        self.fuse = ResBlock(c[3] + self.in_hand.out_channels, c[3])
        # decoder, deepest first: (ResBlock on [skip, up], 1×1 reduction to the next skip's width)
        self.up = nn.ModuleList(
            nn.Sequential(ResBlock(2 * c[i], c[i]), nn.Conv2d(c[i], c[i - 1], 1, bias=False))
            for i in (3, 2, 1)
        )
        self.up_last = ResBlock(2 * c[0], c[0])
        self.heads = FP32Head(nn.Conv2d(c[0], 2, 1, bias=True))
        self.embedding_channels = c[3]

    def forward(self, heightmap: torch.Tensor, in_hand: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skips = [self.stem(heightmap)]
        for block in self.down:
            skips.append(block(F.max_pool2d(skips[-1], 2)))
        x = self.bottleneck(skips.pop())
        hand = self.in_hand(in_hand)
        if hand.shape[-2:] != x.shape[-2:]:
            hand = F.adaptive_avg_pool2d(hand, x.shape[-2:])
        e = self.fuse(torch.cat([x, hand], dim=1))
        x = e
        for block in self.up:
            skip = skips.pop()
            up = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([skip, up], dim=1))
        skip = skips.pop()
        up = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.heads(self.up_last(torch.cat([skip, up], dim=1))), e


class QHead(nn.Module):
    """q2..q5: encode the f_i image with H as extra channels, join with e(s), output (B, 2, n) [pick, place].

    ``paper``: flatten both 8×8 maps, Linear(2·256·64 → 1024) → ReLU → Linear(1024 → 2n).
    ``compact``: global average pooling of both maps, Linear(2·256 → 256) → ReLU → Linear(256 → 2n).
    """

    def __init__(self, image_channels: int, n: int, embedding_channels: int, size: str, width: float) -> None:
        super().__init__()
        self.encoder = ImageEncoder(image_channels, width)
        self.flatten = size == "paper"
        features = self.encoder.out_channels + embedding_channels
        if self.flatten:
            features *= 64
        hidden = _ch(1024 if self.flatten else 256, width)
        self.hidden = nn.Linear(features, hidden)
        self.out = FP32Head(nn.Linear(hidden, 2 * n))
        self.n = n

    def forward(self, image: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        own = self.encoder(image)
        if self.flatten:
            x = torch.cat([own.flatten(1), embedding.flatten(1)], dim=1)
        else:
            x = torch.cat([own.mean(dim=(2, 3)), embedding.mean(dim=(2, 3))], dim=1)
        return self.out(F.relu(self.hidden(x))).view(-1, 2, self.n)


def rotation_grids(thetas: torch.Tensor, size: int) -> torch.Tensor:
    """Sampling grids (K, size, size, 2) whose output at offset (u, v) from the image centre reads the input at
    centre + Rz(θ)·(u, v) (rows = u, columns = v), the gripper-frame convention of ``rotated_crop``."""
    c, s = torch.cos(thetas), torch.sin(thetas)
    zero = torch.zeros_like(c)
    # affine_grid maps output (col, row) to input (col, row): col' = c·col + s·row, row' = −s·col + c·row
    theta = torch.stack([torch.stack([c, s, zero], -1), torch.stack([-s, c, zero], -1)], dim=1)
    return F.affine_grid(theta, [thetas.shape[0], 1, size, size], align_corners=False)


class FCNQ(nn.Module):
    """FCN baseline (x-y-θ): the q1 U-Net on 8 rotated copies of the padded heightmap, maps rotated back.

    ``forward(heightmap (B,1,128,128), in_hand)`` → (Q (B,2,8,128,128), e(s) of the unrotated copy). With
    ``rotation`` (B,) θ indices, only each sample's own rotated copy: Q (B,2,1,128,128), so a loss that reads
    Q at the stored θ alone costs one U-Net pass a sample instead of eight."""

    def __init__(self, in_hand_channels: int, width: float, thetas: torch.Tensor) -> None:
        super().__init__()
        self.unet = UNetQ1(in_hand_channels, width)
        self.register_buffer("thetas", thetas.float(), persistent=False)

    def forward(
        self, heightmap: torch.Tensor, in_hand: torch.Tensor, rotation: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, _, h, w = heightmap.shape
        if rotation is None:  # every sample × every θ, sample-major
            k = self.thetas.shape[0]
            thetas = self.thetas.repeat(b)
            heightmap, in_hand = heightmap.repeat_interleave(k, 0), in_hand.repeat_interleave(k, 0)
        else:
            k, thetas = 1, self.thetas[rotation]
        grids = rotation_grids(thetas, h).to(heightmap.dtype)
        rotated = F.grid_sample(heightmap, grids, align_corners=False, padding_mode="zeros")
        q, e = self.unet(rotated, in_hand)
        back = rotation_grids(-thetas, h).to(q.dtype)
        q = F.grid_sample(q, back, align_corners=False, padding_mode="zeros")
        return q.view(b, k, 2, h, w).transpose(1, 2), e.view(b, k, *e.shape[1:])[:, 0]


class QNetworks(nn.Module):
    """All Q networks of one agent: ``nets[0]`` is q1 (U-Net or FCN), ``nets[1:]`` are q2..q_n."""

    def __init__(self, spec: NetSpec) -> None:
        super().__init__()
        self.spec = spec
        thetas = torch.linspace(0.0, 7.0 * torch.pi / 8.0, 8, dtype=torch.float64)
        if spec.architecture == "fcn":
            q1: nn.Module = FCNQ(spec.in_hand_channels, spec.width, thetas)
            heads: list[nn.Module] = []
        else:
            q1 = (
                C4UNetQ1(ImageEncoder(spec.in_hand_channels, spec.width), spec.width)
                if spec.q1_symmetry == "c4"
                else UNetQ1(spec.in_hand_channels, spec.width)
            )
            e_ch = q1.embedding_channels
            heads = [
                QHead(c + spec.in_hand_channels, n, e_ch, spec.size, spec.width)
                for c, n in zip(spec.head_image_channels, spec.levels[1:], strict=True)
            ]
        self.nets = nn.ModuleList([q1, *heads])
        self.channels_last = False
        for m in self.modules():
            if isinstance(m, nn.Conv2d) and m.weight.device.type != "meta":
                nn.init.xavier_normal_(m.weight)

    def use_channels_last(self) -> QNetworks:
        """Store convolutions channels-last and feed q1 that way (the fast layout for bf16 on CPU)."""
        self.to(memory_format=torch.channels_last)
        self.channels_last = True
        for m in self.modules():
            if isinstance(m, C4Conv):  # builds its kernel on each call: told the layout to build it in
                m.channels_last = True
        return self

    def pad(self, heightmap: torch.Tensor) -> torch.Tensor:
        """(B, H, W) → (B, 1, C, C) for the canvas side C, zero-padded symmetrically (pixel (i, j) lands at
        (i + lo, j + lo), lo = (C − H) // 2, where ``unpad`` reads it back)."""
        lo = (self.spec.canvas - heightmap.shape[-1]) // 2
        hi = self.spec.canvas - heightmap.shape[-1] - lo
        return F.pad(heightmap[:, None], (lo, hi, lo, hi))

    def unpad(self, q: torch.Tensor) -> torch.Tensor:
        """The canvas maps (…, C, C) cropped back to the heightmap's (…, H, W) action grid."""
        lo = (self.spec.canvas - self.spec.heightmap_size) // 2
        return q[..., lo : lo + self.spec.heightmap_size, lo : lo + self.spec.heightmap_size]

    def q1(
        self, heightmap: torch.Tensor, in_hand: torch.Tensor, rotation: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Q over pixels (B, 2, H·W) — FCN: (B, 2, 8·H·W), θ-major, or with ``rotation`` (B,) θ indices only
        that θ's map, (B, 2, H·W) — and e(s)."""
        x = self.pad(heightmap)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if rotation is not None:
            if self.spec.architecture != "fcn":
                raise ValueError("q1(rotation=...) is the FCN's; ASRSE3's q1 has no θ maps")
            q, e = self.nets[0](x, in_hand, rotation)
        else:
            q, e = self.nets[0](x, in_hand)
        return self.unpad(q).flatten(2), e

    def head(self, level: int, image: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Q of level ``level`` (2..n) from its (C+C_h, 24, 24) image and e(s): (B, 2, n_level)."""
        return self.nets[level - 1](image, embedding)


def build_networks(cfg: Config) -> QNetworks:
    """The networks a run config describes, freshly initialised (Xavier-normal convolutions)."""
    return QNetworks(net_spec(cfg))


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
