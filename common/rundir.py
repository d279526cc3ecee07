"""The run folder's layout (docs/design.md §9): every file a run leaves, named in one place.

As ``Keys`` owns the Zenoh key expressions, ``RunDir`` owns the file names: the supervisor and every role
build their paths through it, so no file name is copied between them::

    rd = RunDir.for_config(cfg, args.run_dir)   # <run.out_dir>/<run.name> unless a folder is given
    rd.checkpoint                               # <root>/learner.ckpt
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from common.config import Config
from common.errors import UsageError
from common.keys import check_chunk


@dataclass(frozen=True)
class RunDir:
    """The files and folders of the run folder ``root``."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @classmethod
    def for_config(cls, cfg: Config, run_dir: str | Path | None = None) -> RunDir:
        """``run_dir`` when given, else ``<run.out_dir>/<run.name>``."""
        return cls(Path(run_dir) if run_dir else Path(cfg.run.out_dir) / cfg.run.name)

    def create(self) -> RunDir:
        """Make the folder (and its parents); a ``UsageError`` names it when that is impossible."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot use '{self.root}' as the run folder: {exc.strerror or exc}") from exc
        return self

    @property
    def config(self) -> Path:
        """The resolved config every role of a supervised run reads."""
        return self.root / "config.yaml"

    @property
    def endpoint(self) -> Path:
        """The supervisor's Zenoh hub endpoint (one line), for ``asrse3 status``."""
        return self.root / "zenoh_endpoint"

    @property
    def checkpoint(self) -> Path:
        """The learner's checkpoint, written atomically."""
        return self.root / "learner.ckpt"

    @property
    def replay(self) -> Path:
        """The replay's segment logs (``expert/``, ``selfplay/``) unless ``replay.storage_dir`` says otherwise."""
        return self.root / "replay"

    def replay_storage(self, cfg: Config) -> Path:
        return Path(cfg.replay.storage_dir) if cfg.replay.storage_dir else self.replay

    @property
    def actors(self) -> Path:
        return self.root / "actors"

    def actor_summary(self, actor: str | int, incarnation: int) -> Path:
        """The summary an actor incarnation leaves when it stops."""
        return self.actors / f"actor-{check_chunk(str(actor), 'actor id')}.{int(incarnation)}.json"

    def expert_dataset(self, task: str, action_space: str, transitions: int) -> Path:
        """Where a cluster launcher keeps the run's expert dataset when the config names none."""
        return self.root / "expert" / f"{task}-{action_space}-{int(transitions)}.expert"

    def actor_incarnation(self, actor_id: int) -> Path:
        """The last incarnation ``--incarnation auto`` gave ``actor_id`` (``common.identity``)."""
        return self.actors / f"incarnation-{int(actor_id)}"

    def inference_summary(self, server_id: str) -> Path:
        """The summary an inference server leaves when it stops."""
        return self.root / f"inference-{check_chunk(str(server_id), 'inference server id')}.json"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def log(self, role: str) -> Path:
        """The log file of the supervised role ``role`` (``replay``, ``learner``, ``actor-3``)."""
        return self.logs / f"{check_chunk(role, 'role name')}.log"

    @property
    def metrics(self) -> Path:
        """Durable scalar metrics (TensorBoard event files, CSV, plots)."""
        return self.root / "metrics"

    @property
    def recordings(self) -> Path:
        """Rerun ``.rrd`` recordings."""
        return self.root / "recordings"

    @property
    def summary(self) -> Path:
        """The supervisor's end-of-run summary (outcome, success curve, exit codes)."""
        return self.root / "summary.json"

    @property
    def summaries(self) -> Path:
        """Every invocation's summary, ``<n>.json`` for the n-th (1 = the first; a continued run adds one)."""
        return self.root / "summaries"

    @property
    def evals(self) -> Path:
        """One JSON line per greedy evaluation the supervisor ran (after pretraining, at the end of a run)."""
        return self.root / "evals.jsonl"

    @property
    def episodes(self) -> Path:
        """One CSV row per finished self-play episode (``common.episodes``, written by the replay), appended
        across continued runs."""
        return self.root / "episodes.csv"
