"""Device, precision and optimiser choices of docs/method.md §5 and docs/design.md §6.

Adam per network with coupled L2 weight decay (torch's ``Adam(weight_decay=…)``) and element-wise gradient
clamping. Precision ``auto`` means plain fp32 on CUDA, as the paper trained, and on a CPU bf16 autocast where
the CPU computes bf16 natively (AVX-512 BW/VL/DQ or AMX on x86: measured 2.9× faster than fp32 on such a Xeon) and
fp32 where it does not (an AVX2-only CPU emulates bf16 and runs slower than fp32); ``bf16`` selects autocast
on either. The Q outputs and every loss stay in fp32.

Threads (``learner.threads``, 0 = auto): the learner takes every core the actors are not using. In
pretraining the actors wait for self-play weights and while the replay's rate limiter holds them they wait
for the learner, so the learner takes every core this process may run on (``os.sched_getaffinity``); while
they play it leaves one core to each actor and inference server on its host (``learner.host_actors``,
default ``actor.count``, + ``inference.servers``) and keeps at least one. ``apply_threads`` is called
between updates and changes torch's intra-op count only when the choice changes.
"""

from __future__ import annotations

import contextlib
import os

import torch
from torch import nn

from common.config import Config, ConfigError


def resolve_device(device: str) -> torch.device:
    """``auto`` → CUDA when present, else CPU; ``cuda`` without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("learner.device is 'cuda' but no CUDA device is available (use auto or cpu)")
    if device not in ("cpu", "cuda"):
        raise ConfigError(f"learner.device must be auto, cpu or cuda, got {device!r}")
    return torch.device(device)


def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bf16 natively on this CPU (torch's own check: AVX-512 BW/VL/DQ or AMX, Arm BF16)."""
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(check is not None and torch.backends.mkldnn.is_available() and check())


def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype on ``device``: bf16 for ``bf16`` and for ``auto`` on a CPU with native bf16, None
    (plain fp32) for ``fp32``, for ``auto`` on CUDA and for ``auto`` on a CPU without native bf16."""
    if precision == "bf16" or (precision == "auto" and device.type == "cpu" and cpu_has_native_bf16()):
        return torch.bfloat16
    if precision in ("fp32", "auto"):
        return None
    raise ConfigError(f"learner.precision must be auto, fp32 or bf16, got {precision!r}")


def autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


def make_optimizers(nets: nn.ModuleList, lr: float, weight_decay: float) -> list[torch.optim.Adam]:
    """One Adam per network (q1..q_n), as the reference trains them; the fused kernel on CUDA."""
    return [
        torch.optim.Adam(
            net.parameters(), lr=lr, weight_decay=weight_decay, fused=next(net.parameters()).is_cuda or None
        )
        for net in nets
    ]


def clamp_gradients(nets: nn.Module, limit: float) -> None:
    """Clamp every gradient element to [−limit, limit] (the reference's ``param.grad.data.clamp_(-1, 1)``)."""
    torch.nn.utils.clip_grad_value_(nets.parameters(), limit)


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, which a container's cpuset narrows)."""
    return len(os.sched_getaffinity(0))


def learner_threads(cfg: Config, actors_busy: bool, cores: int | None = None) -> int:
    """The learner's torch thread count (module docstring): ``learner.threads`` when positive; else all
    ``cores`` while the actors are not playing (pretraining, held by the rate limiter), otherwise the cores
    minus the actors and inference servers sharing this host, at least 1."""
    if cfg.learner.threads > 0:
        return cfg.learner.threads
    if cfg.learner.threads < 0:
        raise ConfigError(f"learner.threads must be 0 (auto) or positive, got {cfg.learner.threads}")
    cores = available_cores() if cores is None else cores
    if not actors_busy:
        return cores
    actors = cfg.actor.count if cfg.learner.host_actors < 0 else cfg.learner.host_actors
    return max(1, cores - actors - cfg.inference.servers)


def apply_threads(cfg: Config, actors_busy: bool) -> int:
    """Set torch's intra-op threads to ``learner_threads`` (only when that changes it); returns the count."""
    n = learner_threads(cfg, actors_busy)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
