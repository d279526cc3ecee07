"""``asrse3 plot RUN...``: PNG plots of one or more run folders, several runs overlaid on one figure.

Reads what a run leaves (``common.ops.metrics``'s ``metrics/scalars.csv``; ``episodes.csv`` when present, the
durable per-episode records) and writes three figures:

- ``success.png``: the paper-style success curve, success averaged over the last ``--window`` self-play
  episodes (default 1000, the paper's and ``run.success_window``'s) against episodes; from ``episodes.csv`` when the run has
  one, else from the ``actor/success`` points of the stats stream;
- ``losses.png``: the learner's total loss and TD error against learner steps (one run: every loss term);
- ``throughput.png``: learner steps/s, actor env steps/s and replay insert / sample rates against minutes.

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

from common.cli import command
from common.episodes import moving_average, read_episodes
from common.errors import UsageError
from common.ops.metrics import CSV_FIELDS, CSV_NAME
from common.rundir import RunDir

FIGURES = ("success.png", "losses.png", "throughput.png")
GAP_MINUTES = 0.5  # no rate for this long: the run was not running (stats come every second)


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
    if run_dir.episodes.is_file():
        success = read_episodes(run_dir.episodes)["success"].astype(np.float64)
    elif "actor/success" in scalars:
        s = scalars["actor/success"]
        success = s.value[np.argsort(s.step, kind="stable")]
    else:
        success = np.zeros(0)
    if not scalars and not len(success):
        raise ValueError(
            f"'{root}' holds no metrics ({csv_path} nor {run_dir.episodes}); is it a run folder?"
        )
    return RunData(root.resolve().name, root, success, scalars)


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


def plot_success(runs: list[RunData], window: int, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    _axes(f"success rate (moving average over {window} episodes)", "self-play episodes", "success rate", ax)
    for run in runs:
        if len(run.success):
            ax.plot(np.arange(1, len(run.success) + 1), moving_average(run.success, window), label=run.name)
    ax.set_ylim(-0.02, 1.02)
    _finish(fig, [ax], path)
    plt.close(fig)


def plot_losses(runs: list[RunData], path: Path) -> None:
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
    _finish(fig, [a, b], path)
    plt.close(fig)


def _broken(
    minutes: np.ndarray, values: np.ndarray, gap: float = GAP_MINUTES
) -> tuple[np.ndarray, np.ndarray]:
    """The series with a NaN wherever no point came for ``gap`` minutes (between two invocations of a
    continued run), so that the line breaks there instead of bridging the pause."""
    cut = np.nonzero(np.diff(minutes) > gap)[0] + 1
    return np.insert(minutes, cut, np.nan), np.insert(values.astype(np.float64), cut, np.nan)


def plot_throughput(runs: list[RunData], path: Path) -> None:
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
                    ax.plot(*_broken((s.wall - run.t0) / 60.0, s.value), label=label, lw=1.0)
    _finish(fig, list(axes), path)
    plt.close(fig)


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
