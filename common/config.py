"""Typed run configuration, loaded from YAML with ``--set a.b=c`` overrides.

One file describes a run and every role reads the same file (docs/design.md §9). Defaults follow docs/method.md §5
and docs/environment.md; unknown keys and values of the wrong type are errors that name the key, so a typo in a
config never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common.actions import MAX_THETA_BINS
from common.errors import Asrse3Error


class ConfigError(Asrse3Error, ValueError):
    """A config file or override is malformed; the message names the offending key."""


@dataclass
class RunConfig:
    name: str = "default"  # run name: the Zenoh key prefix and the run folder <out_dir>/<name>
    seed: int = 0  # base seed of envs, exploration and network initialisation
    out_dir: str = "runs"  # folder that holds the run folders
    success_window: int = 1000  # episodes in the moving average of the success curve (the paper's 1000)
    # greedy evaluation episodes (held-out seeds) asrse3 train runs after pretraining and at the end (0: none)
    eval_episodes: int = 5


@dataclass
class EnvConfig:
    task: str = "2s"  # task name (docs/environment.md §4), e.g. 2s, 4h1, h4, imdis, ramp-h3
    action_space: str = "xyt"  # "xyt" (x, y, θ) or "6dof" (x, y, z, θ, φ, ψ)
    workspace_x: tuple[float, float] = (0.35, 0.65)  # m, workspace in x (world frame)
    workspace_y: tuple[float, float] = (-0.15, 0.15)  # m, workspace extent in y
    workspace_z: tuple[float, float] = (0.0, 0.3)  # m, heights the heightmap is clipped to
    heightmap_size: int = 90  # heightmap pixels per side (0.3 m / 90 = 3.3 mm a pixel)
    theta_bins: int = 8  # θ values of the action grid over [0, π): 8 (22.5°) as in the paper; DDPG: 180 (1°)
    time_step: float = 1.0 / 240.0  # s, pybullet simulation step
    gravity: float = -9.81  # m/s², along z
    solver_iterations: int = 50  # pybullet constraint solver iterations per step
    floor_stiffness: float = 3000.0  # contact stiffness of the floor plane
    floor_damping: float = 100.0  # contact damping of the floor plane
    friction: float = 1.0  # lateral friction of objects and fingers
    block_scale: float = 0.6  # object size as a multiple of the 5 cm reference block (0.6: a 3 cm cube)
    object_mass: float = 0.1  # kg per object
    max_steps: int = 0  # actions per episode; 0: the task's own cap (10, or 20 for h4)
    settle_max_steps: int = 120  # cap on simulation steps spent waiting for objects to come to rest
    settle_linear: float = 0.001  # m/s, objects count as at rest below this speed
    settle_angular: float = 0.01  # rad/s, and below this angular speed
    perlin_noise: float = 0.0  # m, amplitude of Perlin noise added to the heightmap; 0 disables it
    pick_z_offset: float = 0.015  # m, a pick closes this far below the top of the picked pixel
    place_z_offset: float = 0.015  # m, a place releases this far above the top of the place pixel
    # Floating gripper (docs/environment.md §2; env-core engineer)
    gripper_open_width: float = 0.065  # m between the open jaws (random shapes are up to 4.9 cm wide)
    approach_distance: float = 0.1  # m from the pre-pose to the pose, along the approach axis
    approach_steps: int = 20  # simulated approach / descent, decelerating to the pose
    close_steps: int = 25  # cap; closing ends early when the fingers stall
    lift_steps: int = 12  # simulated steps of the lift back to the pre-pose
    finger_speed: float = 0.5  # m/s per finger
    # N per finger: at 5 N one finger pushing a cube on a slope stalled before the other touched it
    grip_force: float = 40.0
    gripper_max_force: float = 500.0  # N of the constraints that move the gripper and hold the grasp
    # Initial placement and goal structures (docs/environment.md §3, §6.1; tasks engineer)
    scatter_padding: float = 0.045  # border padding of object centres
    scatter_padding_big: float = 0.06  # the same for bricks and roofs
    scatter_min_distance: float = 0.072  # m, least distance between scattered object centres
    scatter_min_distance_big: float = 0.102  # pairs involving a brick or roof
    drop_height: float = 0.02  # m, scattered objects are dropped from this far above the floor
    goal_base_gap: tuple[float, float] = (0.063, 0.066)  # base centre distance, h2/h3/h4
    goal_base_gap_im: tuple[float, float] = (0.081, 0.084)  # the same for imdis/imran/imh2/imh3
    reset_settle_steps: int = 240  # cap on settling a freshly built scene (scatter or goal structure)
    goal_border_margin: float = 0.02  # a goal structure's footprint stays this far inside the workspace
    # Ramp boards (docs/environment.md §5)
    ramp_board_size: tuple[float, float, float] = (0.4, 0.2, 0.01)  # along the strip, up the slope, thick
    ramp_inner_offset: tuple[float, float] = (0.02, 0.10)  # inner edge from the centre line, each side
    ramp_slope_deg: tuple[float, float] = (0.0, 30.0)  # degrees, range of each board's slope
    ramp_height: tuple[float, float] = (0.0, 0.01)  # inner-edge height


@dataclass
class ModelConfig:
    architecture: str = "asrse3"  # "asrse3" (the q1..q5 chain) or "fcn" (one net, 8 θ maps)
    size: str = "compact"  # "paper" (the paper's layer sizes) or "compact" (pooled heads)
    width: float = 1.0  # channel multiplier (tests and CPU runs use < 1)
    # Scale of the x-y-θ q2 input (f2 crop and in-hand image, metres → pixel units). docs/method.md scales only
    # the 6-DOF crops (×300, to match the voxel counts); unscaled x-y-θ crops (0–0.03) left θ at chance in
    # our 2s pretraining, ×300 learns it. 1.0 gives the paper text's unscaled input.
    xyt_crop_scale: float = 300.0
    # Side of the zero-padded square canvas of q1 (a multiple of 16 holding env.heightmap_size); 0: the paper's 128
    # for size paper and the FCN (which rotates it), the smallest multiple of 16 for compact (96: 0.56x the work)
    canvas: int = 0
    # "c4": a q1 U-Net exactly equivariant to quarter turns of the scene by weight tying (learner/c4_unet.py; the
    # plain net's channel counts, so the same work per update and a quarter of q1's weights); "none": the paper's
    q1_symmetry: str = "none"


@dataclass
class AgentConfig:
    algorithm: str = "sdqfd"  # sdqfd | dqfd | adet | dqn | bc (docs/method.md §3) | ddpg (learner/ddpg.py)
    gamma: float = 0.9  # discount factor
    target: str = "nstep"  # "nstep": every level to r + γ max q_n(s'); "1step": the appendix's chain
    margin: float = 0.1  # l, the large-margin penalty of non-expert actions (SDQfD, DQfD)
    margin_weight: float = 0.1  # weight of the margin loss next to the TD loss (SDQfD, DQfD)
    margin_variant: str = "paper"  # SDQfD margin as in the paper or as in the released code ("reference")
    adet_beta_q1: float = 10.0  # ADET softmax temperature β of the q1 level
    adet_beta_rest: float = 1.0  # ADET softmax temperature β of the q2..q5 levels
    adet_weight: float = 0.01  # weight of the ADET cross-entropy loss
    huber_delta: float = 1.0  # δ of the Huber TD loss
    explore_min_height: float = 0.01  # m; ε-random pixels are drawn among pixels above it (any pixel if none)
    # "objects": greedy and ε-random actions only where the gripper is above an object (common/masks.py;
    # the paper's Section 5.1 DQN comparison); "picks": the same on PICKs only (empty gripper), places unmasked;
    # "none": the greedy chain may choose any pixel
    action_mask: str = "none"
    mask_window: int = 4  # half-width (px) of the heuristic-z window that must hold an object pixel
    ddpg_noise: float = 0.1  # σ of the Gaussian exploration noise on DDPG's tanh actions (in [-1, 1])


@dataclass
class LearnerConfig:
    device: str = "auto"  # "auto", "cpu", "cuda"
    precision: str = "auto"  # "auto" (fp32 on CUDA; bf16 autocast on a CPU with native bf16), "fp32", "bf16"
    lr: float = 5e-5  # Adam learning rate
    weight_decay: float = 1e-5  # Adam L2 weight decay
    grad_clamp: float = 1.0  # every gradient element is clamped to [-grad_clamp, grad_clamp]
    batch_size: int = 32  # transitions per update
    target_update: int = 100  # updates between copies of the online nets into the target nets
    pretrain_steps: int = 10000  # updates on expert data before self-play starts
    total_steps: int = 0  # 0: until the actors' episode budget is spent
    weights_every: int = 100  # updates between weight broadcasts to the actors
    checkpoint_seconds: float = 300.0  # s between learner checkpoints (and one at the end)
    prefetch: int = 2  # batches requested ahead of the update that needs them
    # "c4": each sampled x-y-θ PICK row turned by a random quarter turn among those exact for it; "c4_places"
    # turns PLACE rows too, exact in their dynamics, not always in their in-hand image (learner/augment.py)
    augment: str = "none"
    lr_decay: str = "none"  # "cosine" or "step" (4 equal drops) from lr to lr·lr_floor over lr_decay_steps
    lr_decay_steps: int = 0  # updates the lr decay spans; 0: learner.total_steps
    lr_floor: float = 0.1  # lr at the end of the decay, as a fraction of learner.lr
    # torch intra-op threads; 0: auto (learner.optim.learner_threads): every core of this process in pretraining
    # and while the replay holds the actors, the cores minus host_actors + inference.servers in self-play (>= 1)
    threads: int = 0
    host_actors: int = -1  # actors sharing this learner's cores (threads auto); -1: actor.count


@dataclass
class ReplayConfig:
    selfplay_capacity: int = 100_000  # self-play table size (FIFO); expert rows are kept
    expert_fraction: float = 0.5  # share of each batch drawn from the expert table
    min_size: int = 32  # self-play transitions stored before the replay serves self-play batches
    samples_per_insert: float = 6.4  # target samples per inserted transition
    # Allowed deviation from the target ratio, in samples per insert: the learner waits above spi + error,
    # the actors (with limit_actors) are held before the ratio can fall below spi − error, so a whole run
    # stays within the band.
    spi_error: float = 0.5
    limit_actors: bool = True  # two-sided limiter: hold actors back (``flow`` hold/go) when they run ahead
    # Sampling weight of a stalled self-play transition (one that left the scene as it was, alone or with the
    # pick before it, or ended its episode without success) against 1 for any other; 1: uniform, the paper's
    stalled_priority: float = 1.0
    expert_path: str = ""  # expert dataset file loaded into the expert table at start (--expert)
    storage_dir: str = ""  # segment log folder; "" means <run dir>/replay
    segment_bytes: int = 64 * 1024 * 1024  # bytes after which the replay's durable log starts a new segment
    # Per-sender admission (replay/admission.py): token buckets checked before a transition is decoded; a
    # refused message is counted (rejected.rate_limited) and not acknowledged, so its actor resends it.
    sender_messages_per_s: float = 1000.0  # transitions/s one sender may sustain; 0: no limit
    sender_bytes_per_s: float = 64.0 * 1024 * 1024  # message bytes/s one sender may sustain; 0: no limit
    sender_burst_seconds: float = 2.0  # seconds of either rate a sender may send at once after idling
    # Actor ids whose `expert: true` transitions go into the expert table (replay/senders.py), comma-separated;
    # "*": any id; "auto": any in the open profile, none in the secure one (only the replay's --expert dataset)
    expert_actors: str = "auto"


@dataclass
class ActorConfig:
    count: int = 2  # actor processes `asrse3 train` starts
    epsilon_start: float = 0.0  # ε of ε-greedy exploration at the first episode
    epsilon_end: float = 0.0  # ε after epsilon_episodes episodes of the whole run
    epsilon_episodes: int = 20000  # episodes (all actors together) of the linear ε schedule
    outbox_size: int = 1024  # transitions an actor holds unacknowledged before send blocks
    resend_seconds: float = 2.0  # s before an unacked transition is resent (≥ 4× ack RTT)
    episodes: int = 0  # per actor; 0 means unbounded
    # "local" or "remote": remote actors ask an inference server (asrse3 inference) for every greedy action and
    # never build the networks nor receive weights; local ones run the chain on broadcast weights (docs/inference.md)
    inference: str = "local"


@dataclass
class ExpertConfig:
    transitions: int = 50_000  # expert transitions `asrse3 expert` generates
    workers: int = 1  # expert generator processes
    place_border: float = 0.06  # m, placed objects stay this far inside the workspace border
    place_clearance: float = 0.081  # m, xy distance of a placed object from every other object
    place_clearance_min: float = 0.075  # m, the same when no spot has place_clearance (crowded floors)
    place_border_min: float = 0.005  # m, last resort: the object's footprint stays this far inside
    place_tries: int = 500  # random floor positions drawn per PLACE (none free: the episode is dropped)
    place_lookahead: int = 32  # free spots checked for leaving room for the objects still to place
    separation: float = 0.072  # m, done when every pair of objects is this far apart (xy)
    above_xy: float = 0.02  # m, an object is "above" another within this |dx| and |dy|
    move_tolerance: float = 0.005  # m, a step may move only the handled object further than this
    place_drop: float = 0.002  # m, 6-DOF places release the object this far above its support
    action_tries: int = 6  # candidate actions tried per expert step (a failed try is taken back)
    # Canonical θ labels for square objects (cubes; x-y-θ): their grasps and floor places use θ in [0, π/2) only,
    # the other half being the same grasp turned a quarter (a departure; false: θ anywhere in [0, π), the paper's)
    canonical_theta: bool = False


@dataclass
class InferenceConfig:
    """The inference servers of remote-mode actors and the ``asrse3 serve`` policy server (docs/inference.md)."""

    max_batch: int = 16  # a batch of act requests closes at this many requests or after max_wait_ms
    max_wait_ms: float = 5.0  # ms after its first request arrived at which a batch closes, full or not
    device: str = "auto"  # "auto" (CUDA when present), "cpu", "cuda"; precision follows learner.precision
    timeout_s: float = 2.0  # a remote actor's wait for one reply before it retries (another server if any)
    retries: int = 3  # tries after the first; when all fail the actor drops the episode, never guesses
    threads: int = 1  # torch threads of a CPU inference server (more wait on each other beside busy actors)
    servers: int = 0  # inference servers asrse3 train starts beside the learner (remote actors need >= 1)


@dataclass
class SecurityConfig:
    """The secure profile of a role (docs/security.md): client over tls/ only, mutual TLS, user/password."""

    enabled: bool = False  # off: the open profile (no TLS, no authentication, no access control)
    dir: str = ""  # folder from `asrse3 certs`: ca.pem, <user>.pem, <user>.key, <user>.password
    user: str = ""  # this process's Zenoh user: replay, learner, operator, inference or actor-<id>
    # (or ASRSE3_ZENOH_USER); the password comes from a file or the environment, never from the command line


@dataclass
class TransportConfig:
    mode: str = "peer"  # "peer", "client" or "router"
    connect: list[str] = field(default_factory=list)  # Zenoh endpoints to connect to, e.g. tcp/10.0.0.5:7447
    listen: list[str] = field(default_factory=list)  # Zenoh endpoints to listen on
    shared_memory: bool = True  # Zenoh shared memory for large payloads between processes on one host
    shm_pool_mb: int = 256  # MiB of the shared-memory pool (weights need more than Zenoh's 16 MiB default)
    zstd: bool = False  # zstd-compress transitions, batches and weights on the wire
    security: SecurityConfig = field(default_factory=SecurityConfig)
    # file of the run's Zenoh user/password that every session presents and requires (usrpwd on plain TCP);
    # `asrse3 train` makes one per run, 0600 (<run dir>/secret/zenoh-users); "": none (docs/security.md)
    run_secret: str = ""


@dataclass
class VizConfig:
    enabled: bool = False  # log to Rerun (a viewer with connect, else a file with save)
    connect: str = ""  # gRPC url of a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    save: str = ""  # .rrd path; used when connect is empty
    every: int = 10  # log all steps (picks and places) of every N-th episode of a sampled actor
    actors: int = 1  # how many actors (ids 0..n-1) log images
    grpc_port: int = 9876  # --viewer: port of the gRPC server asrse3 train serves and every role streams to
    web_port: int = 9090  # --viewer web: port of the web viewer page
    server_memory: str = "1MiB"  # --viewer: newest data the server replays to a late viewer
    bind: str = "127.0.0.1"  # --viewer: the address the gRPC server and web viewer listen on (0.0.0.0: all)
    probe_every: int = 10  # learner steps between Rerun logs of a fixed expert state's Q-maps (0: off)


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    viz: VizConfig = field(default_factory=VizConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif tp is str:
        if isinstance(value, str):
            return value
    elif origin is tuple:
        args = typing.get_args(tp)
        if isinstance(value, (list, tuple)) and len(value) == len(args):
            return tuple(
                _coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
    elif origin is list:
        (arg,) = typing.get_args(tp)
        if isinstance(value, (list, tuple)):
            return [_coerce(v, arg, f"{key}[{i}]") for i, v in enumerate(value)]
    elif isinstance(tp, types.UnionType):
        raise TypeError(f"union config types are not supported ({key})")
    raise ConfigError(f"config key '{key}': expected {getattr(tp, '__name__', tp)}, got {value!r}")


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.') or '<root>'}': expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            raise ConfigError(f"unknown config key '{prefix}{key}' (known: {', '.join(sorted(names))})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, f"{prefix}{key}.")
        else:
            kwargs[key] = _coerce(value, tp, f"{prefix}{key}")
    return cls(**kwargs)


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"override '{item}' must look like section.key=value")
    dotted, raw = item.split("=", 1)
    path = [p for p in dotted.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override '{item}' has an empty key")
    try:
        return path, yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(
            f"override '{item}': the value is not valid YAML: {' '.join(str(exc).split())}"
        ) from exc


def _validate(cfg: Config) -> None:
    choices = {
        "env.action_space": (cfg.env.action_space, ("xyt", "6dof")),
        "model.architecture": (cfg.model.architecture, ("asrse3", "fcn")),
        "model.size": (cfg.model.size, ("paper", "compact")),
        "agent.algorithm": (cfg.agent.algorithm, ("sdqfd", "dqfd", "adet", "dqn", "bc", "ddpg")),
        "agent.action_mask": (cfg.agent.action_mask, ("none", "objects", "picks")),
        "learner.augment": (cfg.learner.augment, ("none", "c4", "c4_places")),
        "model.q1_symmetry": (cfg.model.q1_symmetry, ("none", "c4")),
        "learner.lr_decay": (cfg.learner.lr_decay, ("none", "cosine", "step")),
        "agent.target": (cfg.agent.target, ("nstep", "1step")),
        "agent.margin_variant": (cfg.agent.margin_variant, ("paper", "reference")),
        "learner.device": (cfg.learner.device, ("auto", "cpu", "cuda")),
        "learner.precision": (cfg.learner.precision, ("auto", "fp32", "bf16")),
        "transport.mode": (cfg.transport.mode, ("peer", "client", "router")),
        "actor.inference": (cfg.actor.inference, ("local", "remote")),
        "inference.device": (cfg.inference.device, ("auto", "cpu", "cuda")),
    }
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise ConfigError(f"config key '{key}': {value!r} is not one of {', '.join(allowed)}")
    if cfg.model.architecture == "fcn" and cfg.env.action_space != "xyt":
        raise ConfigError("config key 'model.architecture': fcn supports only env.action_space=xyt")
    if not 2 <= cfg.env.theta_bins <= MAX_THETA_BINS:
        raise ConfigError(
            f"config key 'env.theta_bins' must lie in [2, {MAX_THETA_BINS}], got {cfg.env.theta_bins}"
        )
    if cfg.model.architecture == "fcn" and cfg.env.theta_bins != 8:
        raise ConfigError(
            "config key 'env.theta_bins': fcn rotates the heightmap to the paper's 8 θ values; set 8"
        )
    if cfg.agent.algorithm == "ddpg" and (
        cfg.env.action_space != "xyt" or cfg.model.architecture != "asrse3"
    ):
        raise ConfigError(
            "config key 'agent.algorithm': ddpg is the x-y-θ baseline with its own networks; it needs "
            f"env.action_space=xyt and model.architecture=asrse3 (got {cfg.env.action_space}, "
            f"{cfg.model.architecture})"
        )
    _validate_updates(cfg)
    _validate_departures(cfg)
    if cfg.agent.mask_window < 0 or cfg.agent.ddpg_noise < 0:
        raise ConfigError("config keys 'agent.mask_window' and 'agent.ddpg_noise' must be >= 0")
    if not 0.0 <= cfg.replay.expert_fraction <= 1.0:
        raise ConfigError("config key 'replay.expert_fraction' must lie in [0, 1]")
    if cfg.model.width <= 0:
        raise ConfigError("config key 'model.width' must be positive")
    if cfg.run.success_window < 1:
        raise ConfigError(f"config key 'run.success_window' = {cfg.run.success_window} must be >= 1")
    inf = cfg.inference
    if not 1 <= inf.max_batch <= 1024:
        raise ConfigError(f"config key 'inference.max_batch' = {inf.max_batch} must lie in [1, 1024]")
    if inf.max_wait_ms < 0 or inf.timeout_s <= 0 or inf.retries < 0 or inf.threads < 0 or inf.servers < 0:
        raise ConfigError(
            "config keys 'inference.max_wait_ms', 'inference.retries', 'inference.threads', 'inference.servers' "
            f"(each >= 0) and 'inference.timeout_s' (> 0) are out of range: {inf.max_wait_ms}, {inf.retries}, "
            f"{inf.threads}, {inf.servers}, {inf.timeout_s}"
        )


def _validate_departures(cfg: Config) -> None:
    """The keys that depart from the paper in the data, the network or the sampling (docs/method.md §5)."""
    if cfg.expert.canonical_theta and cfg.env.action_space != "xyt":
        raise ConfigError(
            "config key 'expert.canonical_theta': folds the x-y-θ grasp angle; a 6-DOF grasp's θ sets its tilt too"
        )
    if cfg.model.q1_symmetry == "c4" and (
        cfg.model.architecture != "asrse3" or cfg.agent.algorithm == "ddpg"
    ):
        raise ConfigError(
            "config key 'model.q1_symmetry': c4 is a q1 U-Net of the asrse3 Q learners (not fcn, not ddpg)"
        )
    if not (math.isfinite(cfg.replay.stalled_priority) and cfg.replay.stalled_priority > 0):
        raise ConfigError(
            f"config key 'replay.stalled_priority' = {cfg.replay.stalled_priority} must be a positive number "
            "(1: uniform sampling)"
        )


def _validate_updates(cfg: Config) -> None:
    """The keys of learner/augment.py, learner/lr_decay.py and the picks mask: only where they are exact."""
    env, lc = cfg.env, cfg.learner
    if lc.augment != "none" and env.action_space != "xyt":
        raise ConfigError(
            "config key 'learner.augment': c4 turns are exact for env.action_space=xyt only (a 6-DOF in-hand "
            "image is the voxel projection of an off-centre crop, which a quarter turn does not keep); set none"
        )
    if lc.augment != "none" and env.theta_bins % 2:
        raise ConfigError(
            f"config key 'learner.augment': c4 turns θ by bins/2 and needs an even env.theta_bins, got "
            f"{env.theta_bins}"
        )
    if lc.augment != "none" and not math.isclose(
        env.workspace_x[1] - env.workspace_x[0], env.workspace_y[1] - env.workspace_y[0]
    ):
        raise ConfigError("config key 'learner.augment': c4 needs a square workspace (env.workspace_x, _y)")
    if lc.lr_decay != "none" and (lc.lr_decay_steps or lc.total_steps) < 1:
        raise ConfigError(
            f"config key 'learner.lr_decay' = {lc.lr_decay} needs learner.lr_decay_steps (or "
            "learner.total_steps) > 0: the number of updates the decay spans"
        )
    if not 0.0 < lc.lr_floor <= 1.0 or lc.lr_decay_steps < 0:
        raise ConfigError(
            f"config keys 'learner.lr_floor' = {lc.lr_floor} (a fraction of lr, in (0, 1]) and "
            f"'learner.lr_decay_steps' = {lc.lr_decay_steps} (>= 0) are out of range"
        )
    if cfg.agent.action_mask == "picks" and cfg.agent.algorithm == "ddpg":
        raise ConfigError(
            "config key 'agent.action_mask': picks masks the Q learners' greedy chain; ddpg takes none or objects"
        )


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Read a YAML run config (or the defaults when ``path`` is None) and apply ``a.b=c`` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file '{p}' does not exist")
        try:
            loaded = yaml.safe_load(p.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file '{p}' is not valid YAML: {' '.join(str(exc).split())}") from exc
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"config file '{p}' must hold a mapping at the top level")
        data = loaded or {}
    for item in overrides or []:
        keys, value = _parse_override(item)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override '{item}': '{k}' is not a section")
        node[keys[-1]] = value
    cfg = _build(Config, data, "")
    _validate(cfg)
    return cfg


def config_from_dict(data: dict[str, Any]) -> Config:
    """Rebuild a config embedded in a checkpoint or dataset header."""
    cfg = _build(Config, data, "")
    _validate(cfg)
    return cfg
