"""The ASRSE3 / FCN agent: batched greedy chain with ε-exploration (acting) and the training update.

Acting (``QActing``, ``greedy_chain``) needs only the networks and encoders, so an actor imports this module
without the training service. ``Agent`` adds target networks, targets, losses and optimisers:

    agent = Agent(cfg)
    metrics = agent.update(batch)   # batch: common.transition.TransitionBatch of numpy arrays

Levels: a1 is the flattened pixel px·S + py (FCN: one level θ·S² + px·S + py over all 8·S² values); level
l ≥ 2 chooses action field l (θ, z, φ, ψ). q_l reads f_l(s, a_1..a_{l−1}) with H as extra channels and
e(s) from q1; g (holding) selects the pick or place head of every level.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from common.actions import ActionGrid, grid_from_config
from common.config import AgentConfig, Config
from common.masks import action_mask, explore_pixels
from common.schema import WireSpec
from common.transition import Observation, TransitionBatch, in_hand_channels
from learner.batches import batch_arrays
from learner.encoders import LevelEncoder
from learner.losses import bootstrap, huber_td, imitation_loss, imitation_weight, one_step_targets
from learner.networks import QNetworks, build_networks, qnet_arch
from learner.optim import autocast, clamp_gradients, make_optimizers, resolve_device, resolve_precision


@dataclass
class ActResult:
    """Chosen actions and the Q-values behind them (selected head), for execution and visualisation."""

    actions: np.ndarray  # (B, n) int64 grid indices (px, py, θ[, z, φ, ψ])
    q_values: list[np.ndarray]  # q1: (B, S, S) (FCN: (B, 8, S, S)); q2..q_n: (B, n_l)
    explored: np.ndarray  # (B,) bool, True where the action is ε-random


# FCN θ maps the loss does not read (Agent._fcn_q1): below any Q, finite so 0-weighted terms stay 0
UNREAD_Q = -1.0e4

_SHORT_NAMES = {"hm": "heightmap", "ih": "in_hand", "g": "holding", "next_hm": "next_heightmap"}
_SHORT_NAMES |= {"next_ih": "next_in_hand", "next_g": "next_holding"}


def select_head(q: torch.Tensor, holding: torch.Tensor) -> torch.Tensor:
    """(B, 2, N) → (B, N): the pick head where g = 0, the place head where g = 1."""
    idx = holding.long().view(-1, 1, 1).expand(-1, 1, q.shape[-1])
    return q.gather(1, idx).squeeze(1)


def to_levels(action: torch.Tensor, nets: QNetworks) -> torch.Tensor:
    """Grid indices (B, n) → per-level indices (B, L)."""
    s = nets.spec.heightmap_size
    pixel = action[:, 0] * s + action[:, 1]
    if nets.spec.architecture == "fcn":
        return (action[:, 2] * s * s + pixel)[:, None]
    return torch.cat([pixel[:, None], action[:, 2:]], dim=1)


def _level_image(
    encoder: LevelEncoder, level: int, hm: torch.Tensor, in_hand: torch.Tensor, action: torch.Tensor
) -> torch.Tensor:
    """f_level(s, a_1..a_{level−1}) with H appended as extra channels: (B, C + C_h, 24, 24)."""
    return torch.cat([encoder(level, hm, action), in_hand * encoder.in_hand_scale], dim=1)


def evaluate_chain(
    nets: QNetworks,
    encoder: LevelEncoder,
    hm: torch.Tensor,
    in_hand: torch.Tensor,
    holding: torch.Tensor,
    action: torch.Tensor,
) -> list[torch.Tensor]:
    """Teacher-forced Q vectors of every level (B, N_l) at the given partial actions (selected head)."""
    q1, e = nets.q1(hm, in_hand)
    qs = [select_head(q1, holding)]
    for level in range(2, len(nets.spec.levels) + 1):
        q = nets.head(level, _level_image(encoder, level, hm, in_hand, action), e)
        qs.append(select_head(q, holding))
    return qs


def mask_q(q: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """q1 values (B, N·S²) with −inf where the pixel mask (B, S, S) is clear (the same pixels in each of
    FCN's θ maps); unchanged without a mask."""
    if mask is None:
        return q
    flat = mask.reshape(q.shape[0], -1)
    return q.masked_fill(~flat.repeat(1, q.shape[1] // flat.shape[1]), -torch.inf)


def greedy_chain(
    nets: QNetworks,
    encoder: LevelEncoder,
    hm: torch.Tensor,
    in_hand: torch.Tensor,
    holding: torch.Tensor,
    explore: torch.Tensor | None = None,
    random_action: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """argmax q1 → argmax q2 → … batched; where ``explore`` is set the level takes ``random_action``'s value
    instead (and later levels condition on it); ``mask`` (B, S, S) bool sets q1 to −inf on the pixels it
    clears (``common.masks``; every θ map of FCN). Returns grid indices (B, n) and each level's Q (B, N_l)."""
    b, s = hm.shape[0], nets.spec.heightmap_size
    n_fields = 3 if nets.spec.action_space == "xyt" else 6
    q1, e = nets.q1(hm, in_hand)
    q = select_head(q1, holding)
    q = mask_q(q, mask)
    first = q.argmax(dim=1)
    if explore is not None:
        first = torch.where(explore, to_levels(random_action, nets)[:, 0], first)
    action = torch.zeros(b, n_fields, dtype=torch.long, device=hm.device)
    pixel = first
    if nets.spec.architecture == "fcn":
        action[:, 2], pixel = first // (s * s), first % (s * s)
    action[:, 0], action[:, 1] = pixel // s, pixel % s
    qs = [q]
    for level in range(2, len(nets.spec.levels) + 1):
        q = select_head(nets.head(level, _level_image(encoder, level, hm, in_hand, action), e), holding)
        choice = q.argmax(dim=1)
        if explore is not None:
            choice = torch.where(explore, random_action[:, level], choice)
        action[:, level] = choice
        qs.append(q)
    return action, qs


def random_actions(
    heightmap: np.ndarray,
    grid: ActionGrid,
    rng: np.random.Generator,
    agent: AgentConfig,
    holding: np.ndarray | None = None,
) -> np.ndarray:
    """ε-exploration (as the reference): a uniformly random pixel among ``common.masks.explore_pixels``
    (on an object; inside the action mask when ``agent.action_mask`` is set, which needs ``holding``, the
    (B,) gripper states; any pixel when none is), the other fields uniform; (B, n) int64."""
    b = heightmap.shape[0]
    allowed = explore_pixels(heightmap, agent, holding).reshape(b, -1)
    scores = np.where(allowed, rng.random(allowed.shape), -1.0)
    px, py = grid.unflat_pixel(scores.argmax(axis=1))
    rest = [rng.integers(0, n, size=b) for n in grid.sizes[2:]]
    return np.stack([px, py, *rest], axis=1).astype(np.int64)


def stack_observations(obs: Observation | Sequence[Observation]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An observation batch as arrays: one ``Observation`` (unbatched or with a leading batch axis) or a list."""
    if isinstance(obs, Observation):
        hm, ih, g = (
            np.asarray(obs.heightmap, np.float32),
            np.asarray(obs.in_hand, np.float32),
            np.asarray(obs.holding),
        )
        if hm.ndim == 2:
            hm, ih, g = hm[None], ih[None], g.reshape(1)
    else:
        hm = np.stack([o.heightmap for o in obs]).astype(np.float32)
        ih = np.stack([o.in_hand for o in obs]).astype(np.float32)
        g = np.array([o.holding for o in obs])
    return hm, ih, g.astype(bool)


def snapshot(state: Mapping[str, torch.Tensor], prefix: str = "") -> dict[str, np.ndarray]:
    """Private fp32, C-contiguous CPU copies of a module's tensors, keys ``prefix + name`` (never views of
    the live parameters, so a snapshot can be encoded on another thread while training goes on)."""
    return {
        f"{prefix}{k}": v.detach()
        .to("cpu", torch.float32)
        .clone(memory_format=torch.contiguous_format)
        .numpy()
        for k, v in state.items()
    }


def check_weights_arch(arch: str | None, own: str) -> None:
    """Weights of another architecture hash (when the message names one) are refused."""
    if arch is not None and arch != own:
        raise ValueError(f"weights arch {arch!r} does not match this policy's architecture {own!r}")


def fitted_state(
    own: Mapping[str, torch.Tensor],
    tensors: Mapping[str, np.ndarray | torch.Tensor],
    what: str,
    prefix: str = "",
) -> dict[str, torch.Tensor]:
    """``tensors`` as a state dict for the module whose own is ``own`` (``what`` names it in errors): the
    same names and shapes, else a ValueError naming the first misfits (``prefix``: the names' prefix there)."""
    missing, unexpected = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise ValueError(f"weights do not fit {what}: missing {missing[:3]}, unexpected {unexpected[:3]}")
    state = {}
    for k, v in tensors.items():
        # decoded wire arrays are read-only views of the message; torch wants writable memory
        t = torch.as_tensor(v if isinstance(v, torch.Tensor) or v.flags.writeable else np.array(v))
        if tuple(t.shape) != tuple(own[k].shape):
            raise ValueError(
                f"weights tensor '{prefix}{k}' has shape {tuple(t.shape)}, expected {tuple(own[k].shape)}"
            )
        state[k] = t
    return state


class ActingBase:
    """What every policy shares (the greedy chain's and DDPG's): the config, the action grid, and the device
    and autocast precision resolved from ``learner.device`` / ``learner.precision`` unless given."""

    def __init__(self, cfg: Config, device: str | None = None, precision: str | None = None) -> None:
        self.cfg = cfg
        self.grid = grid_from_config(cfg.env)
        self.device = resolve_device(device or cfg.learner.device)
        self.amp = resolve_precision(precision or cfg.learner.precision, self.device)


class Checkpointed:
    """The checkpoint layout every trainable agent shares (arch, step, nets, target, optimizers): a mixin over
    an agent's ``arch``, ``step``, ``nets``, ``target`` and ``optimizers``."""

    arch: str
    step: int
    nets: torch.nn.Module
    target: torch.nn.Module
    optimizers: list[torch.optim.Optimizer]

    def state_dict(self) -> dict:
        """Networks, targets, optimisers and the step counter (for checkpoints); like torch's, the tensors share
        storage with the live ones, so serialise (or copy) before training on."""
        return {
            "arch": self.arch,
            "step": self.step,
            "nets": self.nets.state_dict(),
            "target": self.target.state_dict(),
            "optimizers": [opt.state_dict() for opt in self.optimizers],
        }

    def load_state_dict(self, state: Mapping) -> None:
        """Restore a ``state_dict``; refuses one of another architecture."""
        if state.get("arch") != self.arch:
            raise ValueError(
                f"checkpoint arch {state.get('arch')!r} does not match this agent's {self.arch!r}"
            )
        if len(state["optimizers"]) != len(self.optimizers):
            raise ValueError(
                f"checkpoint has {len(state['optimizers'])} optimizers, expected {len(self.optimizers)}"
            )
        self.nets.load_state_dict(state["nets"])
        self.target.load_state_dict(state["target"])
        for opt, s in zip(self.optimizers, state["optimizers"], strict=True):
            opt.load_state_dict(copy.deepcopy(s))  # torch would alias same-device moment tensors
        self.step = int(state["step"])


class QActing(ActingBase):
    """Networks + greedy chain: what an actor needs to act (``act``) and to take new weights."""

    def __init__(self, cfg: Config, device: str | None = None, precision: str | None = None) -> None:
        super().__init__(cfg, device, precision)
        self.arch = qnet_arch(cfg)
        self.nets = build_networks(cfg).to(self.device)
        if self.device.type == "cpu":
            self.nets.use_channels_last()  # faster on CPU in fp32 and bf16 alike (measured 1.3-1.7× on q1)
        self.encoder = LevelEncoder(self.grid, cfg.model.xyt_crop_scale).to(self.device)
        self.in_hand_channels = in_hand_channels(cfg.env.action_space)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(array))
        if self.device.type == "cuda":
            return t.pin_memory().to(self.device, non_blocking=True)
        return t

    def _check_obs(self, prefix: str, hm: np.ndarray, ih: np.ndarray, g: np.ndarray) -> None:
        s, c = self.grid.size, self.in_hand_channels
        b = hm.shape[0]
        if hm.shape != (b, s, s):
            raise ValueError(f"{prefix}heightmap must have shape (B, {s}, {s}), got {hm.shape}")
        if ih.shape != (b, c, 24, 24):
            raise ValueError(f"{prefix}in_hand must have shape ({b}, {c}, 24, 24), got {ih.shape}")
        if g.shape != (b,):
            raise ValueError(f"{prefix}holding must have shape ({b},), got {g.shape}")

    def _mask(
        self, hm: np.ndarray | torch.Tensor, g: np.ndarray | torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """``agent.action_mask`` of a heightmap batch as a tensor on this device (None without a mask); ``g``,
        the holding flags, is what the ``objects`` (pick or place reach) and ``picks`` masks need."""
        if self.cfg.agent.action_mask == "none":
            return None
        if not isinstance(hm, torch.Tensor):
            hm = self._tensor(hm)
        return action_mask(hm, self.cfg.agent, g)

    @torch.inference_mode()
    def act(
        self,
        obs: Observation | Sequence[Observation],
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> ActResult:
        """Greedy chain on a batch of observations, each sample ε-random with probability ``epsilon``."""
        hm, ih, g = stack_observations(obs)
        self._check_obs("obs.", hm, ih, g)
        b = hm.shape[0]
        explored = np.zeros(b, dtype=bool)
        explore = random = None
        if epsilon > 0.0:
            if rng is None:
                raise ValueError("act: epsilon > 0 needs an rng (numpy Generator)")
            explored = rng.random(b) < epsilon
            explore = self._tensor(explored)
            random = self._tensor(random_actions(hm, self.grid, rng, self.cfg.agent, g))
        mask = self._mask(hm, g)
        with autocast(self.device, self.amp):
            actions, qs = greedy_chain(
                self.nets,
                self.encoder,
                self._tensor(hm),
                self._tensor(ih),
                self._tensor(g),
                explore,
                random,
                mask,
            )
        s = self.grid.size
        q_values = [q.float().cpu().numpy() for q in qs]
        q_values[0] = q_values[0].reshape((b, 8, s, s) if self.nets.spec.architecture == "fcn" else (b, s, s))
        return ActResult(actions.cpu().numpy(), q_values, explored)

    def weights(self) -> dict[str, np.ndarray]:
        """A snapshot of the online networks (``snapshot``)."""
        return snapshot(self.nets.state_dict())

    def load_weights(self, tensors: Mapping[str, np.ndarray | torch.Tensor], arch: str | None = None) -> None:
        """Replace the online weights; ``arch`` (the message's hash), when given, must equal this policy's."""
        check_weights_arch(arch, self.arch)
        self.nets.load_state_dict(fitted_state(self.nets.state_dict(), tensors, "the networks"))


class Agent(Checkpointed, QActing):
    """QActing + target networks, TD/imitation losses and Adam per network (docs/method.md §3, §5)."""

    def __init__(self, cfg: Config, device: str | None = None, precision: str | None = None) -> None:
        super().__init__(cfg, device, precision)
        self.target = copy.deepcopy(self.nets).requires_grad_(False)
        lc, ac = cfg.learner, cfg.agent
        self.optimizers = make_optimizers(self.nets.nets, lc.lr, lc.weight_decay)
        n_levels = len(self.nets.spec.levels)
        self.imitation = [imitation_loss(ac, level) for level in range(1, n_levels + 1)]
        self.imitation_weight = imitation_weight(ac)
        self.uses_td = ac.algorithm != "bc"
        # False times the FCN's all-θ baseline path (bench, tests)
        self.fcn_partial_maps = self.nets.spec.architecture == "fcn"
        self.schema = WireSpec.from_config(cfg).schema
        self.step = 0

    def sync_target(self) -> None:
        """Hard copy of the online networks into the target networks."""
        self.target.load_state_dict(self.nets.state_dict())

    def _batch_tensors(self, batch: TransitionBatch) -> dict[str, torch.Tensor]:
        """Tensors of the run schema's arrays (``learner.batches.batch_arrays`` checks names, shapes, bounds)
        by batch name, plus the short names the loss code uses."""
        t = {k: self._tensor(v) for k, v in batch_arrays(batch, self.schema).items()}
        return t | {short: t[name] for short, name in _SHORT_NAMES.items()}

    @torch.no_grad()
    def _targets(self, t: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        gamma, n_levels = self.cfg.agent.gamma, len(self.nets.spec.levels)
        if self.cfg.agent.target == "nstep":
            return [
                bootstrap(t["reward"], t["done"], self._next_value(t, self._target_chain), gamma)
            ] * n_levels
        inner = []
        if n_levels > 1:
            qs = evaluate_chain(self.target, self.encoder, t["hm"], t["ih"], t["g"], t["action"])
            inner = [q.float().amax(dim=1) for q in qs[1:]]
        v = self._next_value(t, self._target_q1)
        return one_step_targets(inner, t["reward"], t["done"], v, gamma)

    def _target_chain(self, hm: torch.Tensor, ih: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """The target nets' last-level Q along their greedy chain (the max over s' ranges over the allowed
        actions only)."""
        return greedy_chain(self.target, self.encoder, hm, ih, g, mask=self._mask(hm, g))[1][-1]

    def _target_q1(self, hm: torch.Tensor, ih: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """The target q1 of the selected head, masked to the allowed actions."""
        return mask_q(select_head(self.target.q1(hm, ih)[0], g).float(), self._mask(hm, g))

    def _next_value(self, t: dict[str, torch.Tensor], q_next: Callable[..., torch.Tensor]) -> torch.Tensor:
        """max_a of ``q_next(next_hm, next_ih, next_g)`` (the target nets' last-level Q of s', masked to the
        allowed actions) on the rows that bootstrap, 0 on ``done`` rows: their target is the reward alone,
        so the target nets never run on a terminal s' (same targets, fewer rows)."""
        live = torch.nonzero(~t["done"].bool()).squeeze(1)
        value = torch.zeros(t["done"].shape[0], device=self.device)
        if len(live):
            q = q_next(t["next_hm"][live], t["next_ih"][live], t["next_g"][live])
            value = value.index_put((live,), q.float().amax(dim=1))
        return value

    def _fcn_q1(self, t: dict[str, torch.Tensor], read_all: np.ndarray) -> torch.Tensor:
        """FCN's q1 for the loss, (B, 2, 8·H·W): all eight θ maps on the ``read_all`` rows (the expert rows an
        imitation term reads; it ranges over every action), elsewhere only the stored θ's map (all the TD
        loss reads), the other maps at a floor no loss term or max picks. One U-Net pass instead of eight on
        those rows, with the same loss and gradients (no layer mixes samples); q_max/q1 there is the max over
        the stored θ's map."""
        b, s2 = len(read_all), self.nets.spec.heightmap_size**2
        n_theta = self.nets.spec.levels[0] // s2
        if read_all.all():
            return self.nets.q1(t["hm"], t["ih"])[0]
        dev = self.device
        full, part = (torch.from_numpy(np.flatnonzero(m)).to(dev) for m in (read_all, ~read_all))
        theta = t["action"][part, 2]
        one, _ = self.nets.q1(t["hm"][part], t["ih"][part], rotation=theta)  # (n, 2, H·W)
        q = torch.full((b, 2, n_theta, s2), UNREAD_Q, dtype=one.dtype, device=dev)
        q = q.index_put((part[:, None], torch.arange(2, device=dev)[None], theta[:, None]), one)
        if len(full):
            every, _ = self.nets.q1(t["hm"][full], t["ih"][full])
            q = q.index_put((full,), every.view(len(full), 2, n_theta, s2).to(q.dtype))
        return q.flatten(2)

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step on a batch; returns per-term and per-level losses, TD errors and Q statistics."""
        t = self._batch_tensors(batch)
        with autocast(self.device, self.amp):
            if self.fcn_partial_maps:
                read_all = batch.expert if self.imitation[0] is not None else np.zeros(len(batch), bool)
                qs = [select_head(self._fcn_q1(t, read_all), t["g"])]
            else:
                qs = evaluate_chain(self.nets, self.encoder, t["hm"], t["ih"], t["g"], t["action"])
            targets = self._targets(t) if self.uses_td else None
        qs = [q.float() for q in qs]
        levels = to_levels(t["action"], self.nets)
        metrics: dict[str, torch.Tensor] = {}
        loss = torch.zeros((), device=self.device)
        for i, q in enumerate(qs):
            name = f"q{i + 1}"
            pred = q.gather(1, levels[:, i : i + 1])[:, 0]
            metrics[f"q_pred/{name}"] = pred.detach().mean()
            metrics[f"q_max/{name}"] = q.detach().amax(dim=1).mean()
            if targets is not None:
                td = huber_td(pred, targets[i], self.cfg.agent.huber_delta)
                loss = loss + td
                metrics[f"loss_td/{name}"] = td.detach()
                metrics[f"td_error/{name}"] = (targets[i] - pred).detach().abs().mean()
                metrics[f"target/{name}"] = targets[i].mean()
            fn = self.imitation[i]
            if fn is not None:
                term = fn(q, levels[:, i], t["expert"])
                loss = loss + self.imitation_weight * term
                metrics[f"loss_{self.cfg.agent.algorithm}/{name}"] = term.detach()
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        clamp_gradients(self.nets, self.cfg.learner.grad_clamp)
        for opt in self.optimizers:
            opt.step()
        self.step += 1
        if self.step % self.cfg.learner.target_update == 0:
            self.sync_target()
        metrics["loss"] = loss.detach()
        if targets is not None:
            metrics["td_error"] = torch.stack([metrics[f"td_error/q{i + 1}"] for i in range(len(qs))]).mean()
        names = list(metrics)
        values = torch.stack([metrics[k].float() for k in names]).cpu().tolist()
        out = dict(zip(names, values, strict=True))
        out["step"] = float(self.step)
        out["expert_fraction"] = float(batch.expert.mean())
        return out
