"""A q1 U-Net that is exactly equivariant to quarter turns of the heightmap (``model.q1_symmetry: c4``).

Turning the scene by 90° turns the pick and place Q-maps with it: q1(rot s)(rot p) = q1(s)(p), for every
weight, by construction instead of by augmentation. Each feature map is a *field* of four orientation
channels (the regular representation of C4); a layer's kernel is stored once per field pair and applied in
its four turned copies (``torch.rot90``) with the orientation axis shifted cyclically, so a quarter turn of
the input turns every map and shifts every field by one orientation. Pools (2×2 on even sides), bilinear
2× upsampling, ReLU and zero padding commute with the turn. With F fields a layer has 4·F channels: at the
plain U-Net's channel counts (``fields`` = channels / 4) the convolution work per update is the same and
the parameters are four times fewer.

The in-hand image does not turn with the scene (a turned scene's grasp sees the same object), so its
features are averaged over the bottleneck's pixels and join every orientation alike. The output is the
orientation sum of each field (a 1×1 invariant head). The canvas must be centred on the heightmap with an
even margin-free turn: a side divisible by 16, the heightmap padded equally on both sides (``QNetworks.pad``).
e(s), the bottleneck, goes to q2.. as it is (4·F channels): those heads are not equivariant.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

ORIENTATIONS = 4


def _turned(kernel: torch.Tensor) -> torch.Tensor:
    """(…, k, k) → (4, …, k, k): the kernel turned by 0..3 quarter turns."""
    return torch.stack([torch.rot90(kernel, r, dims=(-2, -1)) for r in range(ORIENTATIONS)])


class C4Conv(nn.Module):
    """A convolution from ``fields_in`` regular fields and ``trivial_in`` plain channels to ``fields_out``
    regular fields, equivariant to quarter turns (see the module docstring); 'same' zero padding."""

    def __init__(
        self, fields_in: int, fields_out: int, k: int, trivial_in: int = 0, bias: bool = False
    ) -> None:
        super().__init__()
        self.k, self.fields_out = k, fields_out
        fan_in = (ORIENTATIONS * fields_in + trivial_in) * k * k
        std = math.sqrt(2.0 / (fan_in + ORIENTATIONS * fields_out * k * k))  # Xavier-normal, as the plain net
        # stored (F_out, F_in·4, k, k), field-major: 4-D, so the net's channels-last conversion applies to it
        self.regular = (
            nn.Parameter(torch.randn(fields_out, fields_in * ORIENTATIONS, k, k) * std) if fields_in else None
        )
        self.trivial = nn.Parameter(torch.randn(fields_out, trivial_in, k, k) * std) if trivial_in else None
        self.bias = nn.Parameter(torch.zeros(fields_out)) if bias else None
        self.channels_last = False  # the kernel's layout, set by ``QNetworks.use_channels_last``

    def weight(self) -> torch.Tensor:
        """The full (4·F_out, 4·F_in + T_in, k, k) kernel; output channel f·4 + r is field f at orientation r."""
        fo, o, k = self.fields_out, ORIENTATIONS, self.k
        parts = []
        if self.regular is not None:
            # orientation r reads input orientation s through the kernel of relative orientation s − r, turned r
            regular = self.regular.reshape(fo, -1, o, k, k)
            turned = [torch.rot90(torch.roll(regular, r, dims=2), r, dims=(-2, -1)) for r in range(o)]
            parts.append(torch.stack(turned, dim=1).reshape(fo * o, -1, k, k))
        if self.trivial is not None:
            parts.append(_turned(self.trivial).transpose(0, 1).reshape(fo * o, -1, k, k))
        return torch.cat(parts, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bias = None if self.bias is None else self.bias.repeat_interleave(ORIENTATIONS)
        w = self.weight()
        if self.channels_last:  # strides set explicitly: for one input channel both layouts look contiguous
            w = torch.empty_like(w, memory_format=torch.channels_last).copy_(w)
        return F.conv2d(x, w, bias, padding=self.k // 2)


class C4ResBlock(nn.Module):
    """The plain net's residual block in fields: conv3 → ReLU → conv3 + shortcut → ReLU, no biases."""

    def __init__(self, fields_in: int, fields_out: int, trivial_in: int = 0) -> None:
        super().__init__()
        self.conv1 = C4Conv(fields_in, fields_out, 3, trivial_in)
        self.conv2 = C4Conv(fields_out, fields_out, 3)
        same = fields_in == fields_out and not trivial_in
        self.shortcut = nn.Identity() if same else C4Conv(fields_in, fields_out, 1, trivial_in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(F.relu(self.conv1(x))) + self.shortcut(x))


def _fields(base: int, width: float) -> int:
    return max(1, int(round(base * width / ORIENTATIONS)))


class C4UNetQ1(nn.Module):
    """``UNetQ1``'s layout (stem, four pooled residual stages, bottleneck fused with the in-hand image, three
    upsampling stages and a last one) in C4 fields; same inputs and outputs (Q-map (B,2,C,C), e(s))."""

    def __init__(self, in_hand: nn.Module, width: float) -> None:
        """``in_hand``: the in-hand image encoder (``out_channels`` features), as the plain net's."""
        super().__init__()
        f = [_fields(k, width) for k in (32, 64, 128, 256, 512)]
        self.stem = nn.Sequential(
            C4Conv(0, f[0], 3, trivial_in=1, bias=True), nn.ReLU(), C4ResBlock(f[0], f[0])
        )
        self.down = nn.ModuleList(C4ResBlock(f[i], f[i + 1]) for i in range(4))
        self.bottleneck = C4Conv(f[4], f[3], 1)
        self.in_hand = in_hand
        self.fuse = C4ResBlock(f[3], f[3], trivial_in=self.in_hand.out_channels)
        self.up = nn.ModuleList(
            nn.Sequential(C4ResBlock(2 * f[i], f[i]), C4Conv(f[i], f[i - 1], 1)) for i in (3, 2, 1)
        )
        self.up_last = C4ResBlock(2 * f[0], f[0])
        self.head_weight = nn.Parameter(torch.randn(2, f[0]) * math.sqrt(2.0 / (f[0] * ORIENTATIONS + 2)))
        self.head_bias = nn.Parameter(torch.zeros(2))
        self.embedding_channels = ORIENTATIONS * f[3]

    def forward(self, heightmap: torch.Tensor, in_hand: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if heightmap.shape[-1] % 16 or heightmap.shape[-1] != heightmap.shape[-2]:
            raise ValueError(
                f"the C4 q1 needs a square canvas with a side divisible by 16, got {heightmap.shape}"
            )
        skips = [self.stem(heightmap)]
        for block in self.down:
            skips.append(block(F.max_pool2d(skips[-1], 2)))
        x = self.bottleneck(skips.pop())
        hand = self.in_hand(in_hand).mean(dim=(-2, -1), keepdim=True).expand(-1, -1, *x.shape[-2:])
        e = self.fuse(torch.cat([x, hand.to(x.dtype)], dim=1))
        x = e
        for block in [*self.up, self.up_last]:
            skip = skips.pop()
            up = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([skip, up], dim=1))  # channels are field-major: the fields stay whole
        b, _, h, w = x.shape
        summed = x.float().view(b, -1, ORIENTATIONS, h, w).sum(dim=2)  # fp32, as the plain net's head
        with torch.autocast(x.device.type, enabled=False):
            q = (
                torch.einsum("bfhw,of->bohw", summed, self.head_weight.float())
                + self.head_bias[:, None, None]
            )
        return q, e
