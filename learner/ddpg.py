"""The DDPG baseline of the paper's DQN comparison (Section 5.1, appendix C), ``agent.algorithm: ddpg``.

Actor: a ResNet over the heightmap I and a small CNN over the in-hand image H, flattened, concatenated and
sent through fully connected layers with a tanh: two 3-vectors (x, y, θ) in [−1, 1], one for PICK and one
for PLACE, g (holding) selecting which. Critic: its own ResNet and CNN plus an FC encoding of the action,
concatenated, then ReLU FC layers to two values (pick, place), g selecting. ``model.size: paper`` builds the
paper's ResNet-34 (3, 4, 6, 3 basic blocks, 64…512 channels), ``compact`` one block a stage (tests, CPU
runs); ``model.width`` scales every channel count. Like the project's other nets: no batch norm.

Acting (``DDPGActing``, what an actor imports) scales the action to the workspace: x, y to the pixel grid,
θ to the grid's range [0, π − π/n]. The env and the wire take grid indices, so the executed and stored
action is the nearest pixel and the nearest θ bin. The DDPG preset's grid has 180 θ bins (1°), so neither
loses anything the gripper could use: the pixel is the paper's 3.3 mm accuracy bound, and the nearest
degree (at most 0.5° off) moves a 3 cm block's corner by under 0.2 mm. With the paper's 8 bins θ would be
quantised to 22.5°. Exploration: Gaussian noise of σ = ``agent.ddpg_noise`` on the tanh outputs, and
ε-random actions as for DQN. With ``agent.action_mask: objects`` the pixel snaps to the nearest allowed one
(common/masks.py).

Training (``DDPGAgent.update``, through the same learner service, replay and weights): the critic regresses
r + γ (1 − done) Q̄(s', μ̄(s')) with the Huber loss at the stored action, μ̄(s') snapped to the grid and the
mask as an executed action is (``DDPGAgent.target_action``), the actor ascends Q(s, μ(s)) less a
small penalty on its pre-tanh outputs (``PRE_TANH_PENALTY``, our choice: it keeps tanh out of saturation);
target nets are hard copies every ``learner.target_update`` steps, as for the Q learners. Weights messages
carry the actor network only (what actors run).
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.actions import ActionGrid
from common.config import Config
from common.masks import action_mask
from common.schema import WireSpec
from common.transition import Observation, TransitionBatch, in_hand_channels
from learner.agent import (
    ActingBase,
    ActResult,
    Checkpointed,
    check_weights_arch,
    fitted_state,
    random_actions,
    snapshot,
    stack_observations,
)
from learner.batches import batch_arrays
from learner.losses import bootstrap, huber_td
from learner.optim import autocast, clamp_gradients

HEIGHT_SCALE = 100.0  # heightmap and in-hand metres → centimetres at the input (values ~0–10, not ~0–0.1)
PAPER_BLOCKS = (3, 4, 6, 3)  # ResNet-34
COMPACT_BLOCKS = (1, 1, 1, 1)
STAGE_CHANNELS = (64, 128, 256, 512)
HIDDEN = 256  # units of the fully connected layers (× model.width)
# The critic's action encoding keeps 64 units at every width. Scaled with the net (8 at width 0.125) the
# 3-vector drowned among the scene's features: on a fixed 2s place the critic's TD loss had not moved after
# 2000 updates, where at 64 units it fell to a third.
ACTION_FEATURES = 64
# The actor's loss adds PRE_TANH_PENALTY · mean(pre-tanh output²): the untrained critic's action gradient
# drives the outputs into tanh's flat tails within tens of updates, where they stay until the critic is sharp.
# On that 2s place the greedy place succeeded from update 500–1500 on with it (4 draws), 1250–1750 without
# (3 draws). At 0.01 it costs under 0.01 of Q anywhere inside ±0.76 of the range.
PRE_TANH_PENALTY = 0.01
SATURATED = 2.0  # |pre-tanh| above it counts as saturated (tanh'(2) = 0.07): ``saturation/actor``, a fraction
ARCH_VERSION = 3  # 2: the scene's feature map is flattened, not pooled; 3: the action encoding is 64 wide


def _ch(base: int, width: float) -> int:
    return max(1, int(round(base * width)))


def ddpg_arch(cfg: Config) -> str:
    """The 16-hex-digit architecture hash of the DDPG networks (weights messages, checkpoints)."""
    spec = {
        "algorithm": "ddpg",
        "size": cfg.model.size,
        "width": float(cfg.model.width),
        "in_hand_channels": in_hand_channels(cfg.env.action_space),
        "heightmap_size": cfg.env.heightmap_size,
        "version": ARCH_VERSION,
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


class BasicBlock(nn.Module):
    """ResNet basic block: conv3×3 (stride) → ReLU → conv3×3, plus the (1×1-projected) shortcut, → ReLU."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.shortcut = nn.Identity() if stride == 1 and cin == cout else nn.Conv2d(cin, cout, 1, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(F.relu(self.conv1(x))) + self.shortcut(x))


class ResNetEncoder(nn.Module):
    """ResNet-34 layout (7×7/2 stem, 3×3/2 max pool, four stages) over I, the last feature map flattened.

    Flattened (3×3 cells at 90 px), as the paper describes, rather than average-pooled as in the
    classification ResNet."""

    def __init__(self, blocks: Sequence[int], width: float, heightmap_size: int) -> None:
        super().__init__()
        chans = [_ch(c, width) for c in STAGE_CHANNELS]
        self.stem = nn.Conv2d(1, chans[0], 7, 2, 3)
        layers: list[nn.Module] = []
        cin = chans[0]
        for stage, (n, cout) in enumerate(zip(blocks, chans, strict=True)):
            for i in range(n):
                layers.append(BasicBlock(cin, cout, 2 if stage > 0 and i == 0 else 1))
                cin = cout
        self.stages = nn.Sequential(*layers)
        with torch.no_grad():
            self.features = self(torch.zeros(1, heightmap_size, heightmap_size)).shape[1]

    def forward(self, heightmap: torch.Tensor) -> torch.Tensor:
        x = F.max_pool2d(F.relu(self.stem(heightmap[:, None] * HEIGHT_SCALE)), 3, 2, 1)
        return self.stages(x).flatten(1)


class HandEncoder(nn.Module):
    """The standard CNN over H (C, 24, 24): three 3×3/2 convolutions with ReLU, flattened (3×3 cells)."""

    def __init__(self, channels: int, width: float) -> None:
        super().__init__()
        c1, c2 = _ch(32, width), _ch(64, width)
        self.convs = nn.Sequential(
            nn.Conv2d(channels, c1, 3, 2, 1),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 3, 2, 1),
            nn.ReLU(),
            nn.Conv2d(c2, c2, 3, 2, 1),
            nn.ReLU(),
        )
        self.features = c2 * 9

    def forward(self, in_hand: torch.Tensor) -> torch.Tensor:
        return self.convs(in_hand * HEIGHT_SCALE).flatten(1)


def _select(out: torch.Tensor, holding: torch.Tensor) -> torch.Tensor:
    """(B, 2, ...) → (B, ...): the pick output where g = 0, the place output where g = 1."""
    return out[torch.arange(out.shape[0], device=out.device), holding.long()]


class DDPGActor(nn.Module):
    """μ(s): (B, 3) actions in [−1, 1] (x, y, θ) of the head g selects."""

    def __init__(self, blocks: Sequence[int], width: float, hand_channels: int, heightmap_size: int) -> None:
        super().__init__()
        self.scene = ResNetEncoder(blocks, width, heightmap_size)
        self.hand = HandEncoder(hand_channels, width)
        hidden = _ch(HIDDEN, width)
        self.fc = nn.Sequential(
            nn.Linear(self.scene.features + self.hand.features, hidden), nn.ReLU(), nn.Linear(hidden, 6)
        )

    def pre_tanh(self, hm: torch.Tensor, in_hand: torch.Tensor, holding: torch.Tensor) -> torch.Tensor:
        """(B, 3) outputs of the head g selects, before the tanh (the actor's loss penalises their size)."""
        x = torch.cat([self.scene(hm), self.hand(in_hand)], dim=1)
        return _select(self.fc(x).view(-1, 2, 3), holding)

    def forward(self, hm: torch.Tensor, in_hand: torch.Tensor, holding: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.pre_tanh(hm, in_hand, holding))


class DDPGCritic(nn.Module):
    """Q(s, a): (B,) of the head g selects, a = (B, 3) in [−1, 1]."""

    def __init__(self, blocks: Sequence[int], width: float, hand_channels: int, heightmap_size: int) -> None:
        super().__init__()
        self.scene = ResNetEncoder(blocks, width, heightmap_size)
        self.hand = HandEncoder(hand_channels, width)
        feat, hidden = ACTION_FEATURES, _ch(HIDDEN, width)
        self.action = nn.Sequential(nn.Linear(3, feat), nn.ReLU())
        self.fc = nn.Sequential(
            nn.Linear(self.scene.features + self.hand.features + feat, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2),
        )

    def forward(
        self, hm: torch.Tensor, in_hand: torch.Tensor, holding: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        x = torch.cat([self.scene(hm), self.hand(in_hand), self.action(action)], dim=1)
        return _select(self.fc(x), holding)


class DDPGNets(nn.Module):
    """The actor and the critic of one config."""

    def __init__(self, cfg: Config) -> None:
        super().__init__()
        blocks = PAPER_BLOCKS if cfg.model.size == "paper" else COMPACT_BLOCKS
        c = in_hand_channels(cfg.env.action_space)
        self.actor = DDPGActor(blocks, cfg.model.width, c, cfg.env.heightmap_size)
        self.critic = DDPGCritic(blocks, cfg.model.width, c, cfg.env.heightmap_size)


def to_unit(action: torch.Tensor, grid: ActionGrid) -> torch.Tensor:
    """Grid indices (B, 3) → the continuous action in [−1, 1]³: pixel centres and θ bins."""
    a = action.float()
    xy = (a[:, :2] + 0.5) / grid.size * 2.0 - 1.0
    theta = a[:, 2:3] / (grid.theta_bins - 1) * 2.0 - 1.0
    return torch.cat([xy, theta], dim=1)


def to_grid(unit: np.ndarray, grid: ActionGrid) -> np.ndarray:
    """Continuous actions (B, 3) in [−1, 1] scaled to the workspace → the nearest pixel and θ bin (int64)."""
    u = np.clip(unit, -1.0, 1.0)
    pixel = np.clip(np.floor((u[:, :2] + 1.0) / 2.0 * grid.size), 0, grid.size - 1)
    last = grid.theta_bins - 1
    theta = np.clip(np.round((u[:, 2:3] + 1.0) / 2.0 * last), 0, last)
    return np.concatenate([pixel, theta], axis=1).astype(np.int64)


def snap_to_mask(action: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Move each action's pixel to the nearest allowed pixel of its (S, S) mask (unchanged when allowed)."""
    b, s, _ = allowed.shape
    rows, cols = np.divmod(np.arange(s * s), s)
    d2 = (rows[None] - action[:, :1]) ** 2 + (cols[None] - action[:, 1:2]) ** 2
    nearest = np.where(allowed.reshape(b, -1), d2, np.iinfo(np.int64).max).argmin(axis=1)
    out = action.copy()
    out[:, 0], out[:, 1] = np.divmod(nearest, s)
    return out


class DDPGActing(ActingBase):
    """DDPG's acting side: the actor network, the scaling to the grid, noise, ε and the mask."""

    def __init__(self, cfg: Config, device: str | None = None, precision: str | None = None) -> None:
        super().__init__(cfg, device, precision)
        self.arch = ddpg_arch(cfg)
        self.nets = DDPGNets(cfg).to(self.device)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(array)).to(self.device)

    @torch.inference_mode()
    def act(
        self,
        obs: Observation | Sequence[Observation],
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> ActResult:
        """μ(s) (plus noise when ``rng`` is given), scaled and snapped to the grid, ε-random with prob ε."""
        hm, ih, g = stack_observations(obs)
        if epsilon > 0.0 and rng is None:
            raise ValueError("act: epsilon > 0 needs an rng (numpy Generator)")
        with autocast(self.device, self.amp):
            unit = self.nets.actor(self._tensor(hm), self._tensor(ih), self._tensor(g)).float().cpu().numpy()
        if rng is not None and self.cfg.agent.ddpg_noise > 0:
            unit = unit + rng.normal(0.0, self.cfg.agent.ddpg_noise, unit.shape)
        actions = to_grid(unit, self.grid)
        allowed = action_mask(hm, self.cfg.agent, g)
        if allowed is not None:
            actions = snap_to_mask(actions, allowed)
        explored = np.zeros(len(hm), dtype=bool)
        if epsilon > 0.0:
            explored = rng.random(len(hm)) < epsilon
            actions[explored] = random_actions(hm, self.grid, rng, self.cfg.agent, g)[explored]
        return ActResult(actions, [], explored)

    def weights(self) -> dict[str, np.ndarray]:
        """A snapshot of the actor network (what actors run), keys ``actor.*`` (``learner.agent.snapshot``)."""
        return snapshot(self.nets.actor.state_dict(), "actor.")

    def load_weights(self, tensors: Mapping[str, np.ndarray | torch.Tensor], arch: str | None = None) -> None:
        """Load the actor network from ``actor.*`` tensors (a weights message or a checkpoint's nets)."""
        check_weights_arch(arch, self.arch)
        mine = {k[len("actor.") :]: v for k, v in tensors.items() if k.startswith("actor.")}
        state = fitted_state(self.nets.actor.state_dict(), mine, "the DDPG actor", "actor.")
        self.nets.actor.load_state_dict(state)


class DDPGAgent(Checkpointed, DDPGActing):
    """DDPGActing + target networks, the critic and actor losses and one Adam each."""

    def __init__(self, cfg: Config, device: str | None = None, precision: str | None = None) -> None:
        super().__init__(cfg, device, precision)
        self.target = copy.deepcopy(self.nets).requires_grad_(False)
        lc = cfg.learner
        self.optimizers = [
            torch.optim.Adam(net.parameters(), lr=lc.lr, weight_decay=lc.weight_decay)
            for net in (self.nets.critic, self.nets.actor)
        ]
        self.schema = WireSpec.from_config(cfg).schema
        self.step = 0

    def sync_target(self) -> None:
        self.target.load_state_dict(self.nets.state_dict())

    def target_action(self, hm: torch.Tensor, in_hand: torch.Tensor, holding: torch.Tensor) -> torch.Tensor:
        """μ̄(s') as an actor would execute it: scaled to the grid, snapped to the mask (``agent.action_mask``),
        back in [−1, 1]³. The critic only ever learns values at grid-valid, allowed actions, so its target
        is read at one of those too, not at a continuous action off the grid or outside the mask."""
        unit = self.target.actor(hm, in_hand, holding).float().cpu().numpy()
        actions = to_grid(unit, self.grid)
        allowed = action_mask(hm.float().cpu().numpy(), self.cfg.agent, holding.cpu().numpy())
        if allowed is not None:
            actions = snap_to_mask(actions, allowed)
        return to_unit(torch.from_numpy(actions), self.grid).to(hm.device)

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        """One critic and one actor step on a batch; returns the losses, TD error, Q statistics and the
        fraction of the actor's pre-tanh outputs beyond ±``SATURATED``."""
        t = {k: self._tensor(v) for k, v in batch_arrays(batch, self.schema).items()}
        hm, ih, g = t["heightmap"], t["in_hand"], t["holding"]
        critic_opt, actor_opt = self.optimizers
        with autocast(self.device, self.amp):
            with torch.no_grad():
                nxt = (t["next_heightmap"], t["next_in_hand"], t["next_holding"])
                q_next = self.target.critic(*nxt, self.target_action(*nxt)).float()
                target = bootstrap(t["reward"], t["done"], q_next, self.cfg.agent.gamma)
            q = self.nets.critic(hm, ih, g, to_unit(t["action"], self.grid)).float()
        critic_loss = huber_td(q, target, self.cfg.agent.huber_delta)
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        clamp_gradients(self.nets.critic, self.cfg.learner.grad_clamp)
        critic_opt.step()
        with autocast(self.device, self.amp):
            pre = self.nets.actor.pre_tanh(hm, ih, g).float()
            q_mu = self.nets.critic(hm, ih, g, torch.tanh(pre)).float()
        actor_loss = -q_mu.mean() + PRE_TANH_PENALTY * pre.square().mean()
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        clamp_gradients(self.nets.actor, self.cfg.learner.grad_clamp)
        actor_opt.step()
        self.nets.critic.zero_grad(set_to_none=True)  # the actor's loss reached the critic's gradients
        self.step += 1
        if self.step % self.cfg.learner.target_update == 0:
            self.sync_target()
        values = (
            torch.stack(
                [
                    critic_loss + actor_loss,
                    critic_loss,
                    actor_loss,
                    q.mean(),
                    target.mean(),
                    (target - q).abs().mean(),
                    (pre.detach().abs() > SATURATED).float().mean(),
                ]
            )
            .detach()
            .cpu()
            .tolist()
        )
        names = ["loss", "loss_td/critic", "loss_actor", "q_pred/critic", "target/critic", "td_error"]
        names.append("saturation/actor")
        out = dict(zip(names, values, strict=True))
        return out | {"step": float(self.step), "expert_fraction": float(batch.expert.mean())}
