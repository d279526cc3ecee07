"""``asrse3 plot`` reads run folders the metrics recorder (and the episode log) left and writes the three PNGs,
one run into its own folder, several overlaid into ``--out``."""

from __future__ import annotations

import time

import numpy as np
from conftest import run_cli
from PIL import Image

from common.episodes import EpisodeLog, EpisodeRecord
from common.ops.metrics import MetricsRecorder
from common.ops.plot import FIGURES, load_run, plot_runs
from common.rundir import RunDir


def _fake_run(root, episodes: int, p_success: float, seed: int) -> None:
    """A run folder written by the real recorder from the stats messages a short run sends."""
    rng = np.random.default_rng(seed)
    rec = MetricsRecorder(RunDir(root).metrics, window=10)
    t = time.time()
    for i in range(episodes):
        step = 5 * i
        learner = {"step": step, "version": i, "loss": 1.0 / (1 + i), "loss_td/q1": 0.5 / (1 + i),
                   "loss_sdqfd/q1": 0.2, "td_error": 0.3 / (1 + i), "steps_per_s": 2.0 + rng.random()}  # fmt: skip
        rec.on_stats("learner", "0", t + i, learner)
        rec.on_stats(
            "replay", "0", t + i, {"insert_rate": 4.0, "sample_rate": 60.0, "sizes": {"selfplay": i}}
        )
        episode = {"success": bool(rng.random() < p_success), "length": 2, "policy_version": i,
                   "steps_per_s": 9.0}  # fmt: skip
        rec.on_stats("actor", str(i % 2), t + i + 0.5, episode)
    rec.close()


def _nonblank(path) -> bool:
    rgb = np.asarray(Image.open(path).convert("RGB"))
    return rgb.shape[0] > 200 and rgb.std() > 5.0


def test_one_run_into_its_folder_and_overlay_of_two(tmp_path):
    a, b = tmp_path / "runs" / "a", tmp_path / "runs" / "b"
    _fake_run(a, 60, 0.2, 0)
    _fake_run(b, 40, 0.9, 1)
    out = run_cli("plot", str(a), "--window", "10", timeout=120)
    assert out.returncode == 0, out.stderr
    for name in FIGURES:
        assert (RunDir(a).metrics / name).is_file() and _nonblank(RunDir(a).metrics / name)
    paths = plot_runs([a, b], tmp_path / "cmp", window=10)
    assert [p.name for p in paths] == list(FIGURES) and all(_nonblank(p) for p in paths)
    assert not np.array_equal(
        np.asarray(Image.open(paths[0])), np.asarray(Image.open(RunDir(a).metrics / FIGURES[0]))
    )


def test_success_curve_prefers_the_episode_records(tmp_path):
    root = tmp_path / "run"
    _fake_run(root, 10, 0.0, 0)  # the stats say: every episode failed
    log = EpisodeLog(RunDir(root).episodes)
    log.append([EpisodeRecord("0", 0, i, i, 5 * i, 1.0, 2, True, "", time.time()) for i in range(12)])
    log.close()
    run = load_run(root)
    assert len(run.success) == 12 and run.success.all()
    assert "learner/loss" in run.scalars and len(run.scalars["learner/loss"].step) == 10


def test_not_a_run_folder_is_one_line_and_exit_2(tmp_path):
    out = run_cli("plot", str(tmp_path))
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "holds no metrics" in out.stderr
