"""``asrse3 plot RUN...``: PNG plots of one or more run folders, several runs overlaid on one figure.

Reads what a run leaves (``common.ops.metrics``'s ``metrics/scalars.csv``; ``episodes.csv`` when present, the
durable per-episode records) and writes three figures:

- ``success.png``: the paper-style success curve, success averaged over the last ``--window`` self-play
  episodes (default 1000, the paper's and ``run.success_window``'s) against episodes; from ``episodes.csv`` when the run has
  one, else from the ``actor/success`` points of the stats stream; the greedy evaluations (``evals.jsonl``)
  as points, the start of self-play and the target-network copies (from the episodes' learner steps) marked;
- ``losses.png``: the learner's total loss and TD error against learner steps (one run: every loss term),
  with the end of pretraining and the target-network copies (every ``learner.target_update`` steps) marked;
- ``throughput.png``: learner steps/s, actor env steps/s and replay insert / sample rates against minutes,
  each a moving average over ``SMOOTH_SECONDS``.

Each ``plot_*`` returns the labels of what it drew (lines, points, marks), which the tests read.

One run writes into ``<run>/metrics/`` (``asrse3 train`` does that at the end of a run); several need ``--out``
or write into ``./plots``.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from common.cli import command
from common.episodes import moving_average, read_episodes
from common.errors import UsageError
from common.ops.greedy import read_evals
from common.ops.metrics import CSV_FIELDS, CSV_NAME
from common.rundir import RunDir

FIGURES = ("success.png", "losses.png", "throughput.png")
GAP_MINUTES = 0.5  # no rate for this long: the run was not running (stats come every second)
SMOOTH_SECONDS = 30.0  # the rates' moving-average window: per-second stats of a bursty sampler are a band
MAX_COPY_MARKS = 60  # more target-network copies than this are not marked (they would cover the plot)
PHASE_COLOUR, COPY_COLOUR, EVAL_COLOUR = "tab:red", "0.6", "black"


@dataclass
class Series:
    """One tag's points: ``step``, ``value`` and ``wall`` (unix seconds) as float arrays."""

    step: np.ndarray
    value: np.ndarray
    wall: np.ndarray


@dataclass
class RunData:
    name: str
    root: Path
    success: np.ndarray  # 0/1 per self-play episode, in order
    scalars: dict[str, Series] = field(default_factory=dict)
    learner_steps: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per episode, from episodes.csv
    evals: list[dict] = field(default_factory=list)  # the greedy evaluations (evals.jsonl)
    pretrain_steps: int = 0  # from the run's config.yaml (0: unknown or none)
    target_update: int = 0

    @property
    def t0(self) -> float:
        walls = [s.wall[0] for s in self.scalars.values() if len(s.wall)]
        return min(walls) if walls else 0.0


def read_scalars(path: Path) -> dict[str, Series]:
    """The CSV mirror as one ``Series`` per tag; raises ValueError naming the file when it is not one."""
    cols: dict[str, list[list[float]]] = defaultdict(lambda: [[], [], []])
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != CSV_FIELDS:
            raise ValueError(f"'{path}' is not a metrics CSV (header {header}, expected {list(CSV_FIELDS)})")
        for row in reader:
            if len(row) != len(CSV_FIELDS):
                continue  # a torn last line of a run that was killed
            try:
                point = (float(row[3]), float(row[5]), float(row[0]))
            except ValueError:
                continue
            c = cols[row[4]]
            for i in range(3):
                c[i].append(point[i])
    return {tag: Series(*(np.asarray(x) for x in c)) for tag, c in cols.items()}


def load_run(root: str | Path) -> RunData:
    """A run folder's scalars and per-episode successes; ValueError when it has neither."""
    run_dir = RunDir(root)
    root, csv_path = run_dir.root, run_dir.metrics / CSV_NAME
    scalars = read_scalars(csv_path) if csv_path.is_file() else {}
    steps = np.zeros(0)
    if run_dir.episodes.is_file():
        rows = read_episodes(run_dir.episodes)
        success, steps = rows["success"].astype(np.float64), rows["learner_step"].astype(np.float64)
    elif "actor/success" in scalars:
        s = scalars["actor/success"]
        success = s.value[np.argsort(s.step, kind="stable")]
    else:
        success = np.zeros(0)
    if not scalars and not len(success):
        raise ValueError(
            f"'{root}' holds no metrics ({csv_path} nor {run_dir.episodes}); is it a run folder?"
        )
    learner = _run_config(run_dir).get("learner", {})
    return RunData(
        root.resolve().name, root, success, scalars, steps, read_evals(run_dir.evals),
        int(learner.get("pretrain_steps", 0)), int(learner.get("target_update", 0)),
    )  # fmt: skip


def _run_config(run_dir: RunDir) -> dict:
    """The run's resolved config as a dict ({} when the folder has none or it is unreadable)."""
    try:
        data = yaml.safe_load(run_dir.config.read_text())
    except (OSError, yaml.YAMLError):
        return {}
    return data if isinstance(data, dict) else {}


def _copies(run: RunData, upto: float) -> np.ndarray:
    """The learner steps of the target-network copies up to ``upto`` (none when there are too many)."""
    if run.target_update < 1 or upto / run.target_update > MAX_COPY_MARKS:
        return np.zeros(0)
    return np.arange(run.target_update, upto + 1, run.target_update, dtype=np.float64)


def _mark_steps(ax, run: RunData, upto: float) -> None:  # noqa: ANN001 - matplotlib Axes
    """The end of pretraining (a red line) and the target copies (grey dotted) on a learner-step axis."""
    for k, step in enumerate(_copies(run, upto)):
        ax.axvline(step, color=COPY_COLOUR, ls=":", lw=0.7, label="target-network copy" if k == 0 else None)
    if 0 < run.pretrain_steps <= upto:
        ax.axvline(run.pretrain_steps, color=PHASE_COLOUR, lw=1.2, label="pretraining ends, self-play starts")


def _mark_episodes(ax, run: RunData) -> None:  # noqa: ANN001 - matplotlib Axes
    """Start of self-play, target copies (at the first episode played after each) and greedy evaluations on
    the success plot's episode axis."""
    if run.pretrain_steps > 0 and len(run.success):
        ax.axvline(
            0, color=PHASE_COLOUR, lw=1.2, label=f"self-play starts (after {run.pretrain_steps} steps)"
        )
    if len(run.learner_steps):
        copies = _copies(run, float(run.learner_steps.max()))
        at = np.unique(np.searchsorted(run.learner_steps, copies[copies > run.pretrain_steps]))
        for k, episode in enumerate(at):
            ax.axvline(
                episode + 1,
                color=COPY_COLOUR,
                ls=":",
                lw=0.7,
                label="target-network copy" if k == 0 else None,
            )
    if run.evals:
        x = [e["episodes"] for e in run.evals]
        y = [e["success_rate"] for e in run.evals]
        n = run.evals[-1]["n"]
        ax.plot(
            x,
            y,
            "D",
            color=EVAL_COLOUR,
            ms=6,
            clip_on=False,
            label=f"greedy evaluation ({n} held-out episodes)",
        )


def _labels(*axes) -> list[str]:  # noqa: ANN002 - matplotlib Axes
    return [
        str(a.get_label()) for ax in axes for a in ax.get_children() if not str(a.get_label()).startswith("_")
    ]


def _axes(title: str, xlabel: str, ylabel: str, ax):  # noqa: ANN001, ANN202 - matplotlib Axes
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    return ax


def _finish(fig, axes, path: Path) -> None:  # noqa: ANN001 - matplotlib Figure
    for ax in axes:
        if ax.lines:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes, color="grey")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plot_success(runs: list[RunData], window: int, path: Path) -> list[str]:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    _axes(f"success rate (moving average over {window} episodes)", "self-play episodes", "success rate", ax)
    for run in runs:
        if len(run.success):
            ax.plot(np.arange(1, len(run.success) + 1), moving_average(run.success, window), label=run.name)
        if len(runs) == 1:
            _mark_episodes(ax, run)
    ax.set_ylim(0.0, 1.0)
    ax.set_xlim(left=0)
    _finish(fig, [ax], path)
    labels = _labels(ax)
    plt.close(fig)
    return labels


def plot_losses(runs: list[RunData], path: Path) -> list[str]:
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    _axes("learner loss", "learner step", "loss", a)
    _axes("TD error (mean |target - Q| over levels)", "learner step", "TD error", b)
    for run in runs:
        tags = [t for t in run.scalars if t.startswith("learner/loss_")] if len(runs) == 1 else []
        for tag in ["learner/loss", *sorted(tags)]:
            s = run.scalars.get(tag)
            if s is not None and len(s.value):
                label = tag.removeprefix("learner/") if len(runs) == 1 else run.name
                a.plot(s.step, s.value, label=label, lw=1.6 if tag == "learner/loss" else 0.9)
        if (s := run.scalars.get("learner/td_error")) is not None:
            b.plot(s.step, s.value, label=run.name)
    for ax in (a, b):
        if ax.lines and all(np.all(ln.get_ydata() > 0) for ln in ax.lines):
            ax.set_yscale("log")
        if len(runs) == 1 and (s := runs[0].scalars.get("learner/loss")) is not None and len(s.step):
            _mark_steps(ax, runs[0], float(s.step.max()))
    _finish(fig, [a, b], path)
    labels = _labels(a, b)
    plt.close(fig)
    return labels


def smooth(wall: np.ndarray, values: np.ndarray, seconds: float = SMOOTH_SECONDS) -> np.ndarray:
    """The moving average of ``values`` over the last ``seconds`` of ``wall`` time at each point."""
    order = np.argsort(wall, kind="stable")
    w, v = wall[order], values[order].astype(np.float64)
    sums = np.concatenate([[0.0], np.cumsum(v)])
    start = np.searchsorted(w, w - seconds, side="left")
    out = np.empty_like(v)
    out[order] = (sums[np.arange(1, len(v) + 1)] - sums[start]) / (np.arange(1, len(v) + 1) - start)
    return out


def _broken(
    minutes: np.ndarray, values: np.ndarray, gap: float = GAP_MINUTES
) -> tuple[np.ndarray, np.ndarray]:
    """The series with a NaN wherever no point came for ``gap`` minutes (between two invocations of a
    continued run), so that the line breaks there instead of bridging the pause."""
    cut = np.nonzero(np.diff(minutes) > gap)[0] + 1
    return np.insert(minutes, cut, np.nan), np.insert(values.astype(np.float64), cut, np.nan)


def plot_throughput(runs: list[RunData], path: Path) -> list[str]:
    import matplotlib.pyplot as plt

    panels = [
        ("learner steps/s", ["learner/steps_per_s"]),
        ("actor env steps/s (per episode, all actors)", ["actor/steps_per_s"]),
        ("replay transitions/s", ["replay/insert_rate", "replay/sample_rate"]),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (title, tags) in zip(axes, panels, strict=True):
        _axes(title, "minutes", "per second", ax)
        for run in runs:
            for tag in tags:
                if (s := run.scalars.get(tag)) is not None and len(s.value):
                    label = run.name if len(tags) == 1 else f"{run.name} {tag.rsplit('/', 1)[1]}"
                    minutes = (s.wall - run.t0) / 60.0
                    ax.plot(*_broken(minutes, smooth(s.wall, s.value)), label=label, lw=1.0)
    for ax in axes:
        ax.set_ylim(bottom=0)
        ax.set_title(f"{ax.get_title()}, {SMOOTH_SECONDS:g} s average", fontsize=10)
    _finish(fig, list(axes), path)
    labels = _labels(*axes)
    plt.close(fig)
    return labels


def plot_runs(roots: list[str | Path], out: str | Path, window: int = 1000) -> list[Path]:
    """Write ``FIGURES`` for the runs ``roots`` (overlaid) into ``out``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    runs = [load_run(r) for r in roots]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name in FIGURES]
    plot_success(runs, window, paths[0])
    plot_losses(runs, paths[1])
    plot_throughput(runs, paths[2])
    return paths


@command("asrse3 plot")
def plot_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="asrse3 plot",
        description="PNG plots (success curve, losses, throughput) of run folders; several runs overlay",
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders (e.g. runs/default)")
    p.add_argument("--out", help="output folder (default: RUN/metrics for one run, ./plots for several)")
    p.add_argument("--window", type=int, default=1000, help="episodes in the success moving average")
    args = p.parse_args(argv)
    if args.window < 1:
        p.error(f"--window must be >= 1, got {args.window}")
    out = args.out or (RunDir(args.runs[0]).metrics if len(args.runs) == 1 else Path("plots"))
    try:
        paths = plot_runs(args.runs, out, args.window)
    except (OSError, ValueError) as exc:
        raise UsageError(str(exc)) from exc
    print("\n".join(str(p) for p in paths))
    return 0
