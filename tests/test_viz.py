"""Rerun logging writes the documented entities, on the shared ``wall_time`` timeline, into real .rrd files that
the rerun CLI reads (``rerun rrd print``)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from common.actions import ActionGrid
from common.config import VizConfig
from common.viz import (
    CHART_BAR,
    CHART_H,
    CHART_LABEL,
    CHOSEN_RGB,
    EXPERT_RGB,
    Viz,
    colormap,
    level_axes,
    level_charts,
    with_colour_bar,
)


def recording_chunks(path: Path) -> dict[str, tuple[int, set[str]]]:
    """``{entity: (rows, timelines)}`` of an .rrd file, from ``rerun rrd print -vv``."""
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    out = subprocess.run(
        [rerun, "rrd", "print", "-vv", str(path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    chunks: dict[str, list] = defaultdict(lambda: [0, set()])
    entity = None
    for line in out.stdout.splitlines():
        if m := re.match(r"Chunk\(\S+\) with (\d+) rows .* - (/\S*) -", line):
            entity = m.group(2)
            chunks[entity][0] += int(m.group(1))
        elif entity is not None:
            chunks[entity][1].update(re.findall(r"index_name: (\w+)", line))
    return {k: (v[0], v[1] - {"log_time"}) for k, v in chunks.items()}


def test_colormap_spans_range_and_colour_bar_runs_max_to_min():
    rgb = colormap(np.array([[0.0, 1.0], [0.5, 0.25]]))
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert not np.array_equal(rgb[0, 0], rgb[0, 1])
    flat = colormap(np.ones((3, 3)))
    assert np.array_equal(flat, np.broadcast_to(flat[0, 0], (3, 3, 3)))
    q = np.add.outer(np.arange(90.0), np.arange(90.0))
    img = with_colour_bar(colormap(q))
    assert img.shape[:2] == (90, 99)
    assert np.array_equal(img[0, -1], colormap(q)[-1, -1]) and np.array_equal(img[-1, -1], colormap(q)[0, 0])


def test_level_charts_mark_the_chosen_bin_and_label_each_level():
    axes = level_axes(ActionGrid("6dof"))
    assert list(axes) == ["q2", "q3", "q4", "q5"] and axes["q3"][0] == "z (cm)"
    values = [np.arange(8.0), np.arange(16.0), -np.arange(7.0), np.zeros(7)]
    img, where, labels = level_charts(values, np.array([7, 0, 3, 6]), axes)
    red = np.all(img == CHOSEN_RGB, axis=-1)
    assert red.any(axis=1).sum() > 0 and len(labels) == 4 and where.shape == (4, 2)
    assert labels[0].startswith("q2: Q over θ (deg) 0..157.5; chosen 157.5 (Q 7)")
    assert "chosen 2 (Q 0)" in labels[1] and "chosen 0 (Q -3)" in labels[2]
    q2_rows = red[CHART_LABEL : CHART_LABEL + CHART_H]
    pitch = CHART_BAR + 2  # q2's chosen bin is its 8th bar
    assert set(np.nonzero(q2_rows.any(axis=0))[0]) == set(range(7 * pitch, 7 * pitch + CHART_BAR))


def _steps(viz: Viz, n: int, levels: int) -> None:
    rng = np.random.default_rng(0)
    hm = rng.random((90, 90), dtype=np.float32) * 0.1
    for t in range(n):
        in_hand = np.full((3 if levels > 1 else 1, 24, 24), 0.02 * t, np.float32)
        qs = [hm] + [rng.random(k) for k in (8, 16, 7, 7)[:levels]]
        viz.log_step(hm, in_hand, qs, np.array([3, 4, 2, 5, 1, 6][: 2 + levels]))


def test_actor_and_learner_entities_on_the_shared_timeline(tmp_path):
    cfg = VizConfig(enabled=True, save=str(tmp_path / "rec" / "run.rrd"), every=2, actors=1)
    actor = Viz(cfg, "test-run", "actor", 0, grid=ActionGrid("6dof"))
    assert actor.wants_episode(4) and not actor.wants_episode(3)
    _steps(actor, 2, levels=4)  # a pick and a place
    actor.log_episode(True, 2)
    actor.close()
    actor.close()  # idempotent
    learner = Viz(cfg, "test-run", "learner", 0, grid=ActionGrid("6dof"))
    learner.log_curves({"learner/loss/td": 0.5, "actors/success_rate": 0.25}, learner_step=7)
    learner.close()
    chunks = recording_chunks(tmp_path / "rec" / "run.actor-0.rrd")
    for entity in ("heightmap", "in_hand", "q1", "q1/labels", "levels", "levels/labels"):
        rows, timelines = chunks[f"/actor/0/{entity}"]
        assert rows == 2 and timelines == {"wall_time"}, (entity, rows, timelines)
    assert chunks["/actor/0/episode/success"][0] == 1
    learner_chunks = recording_chunks(tmp_path / "rec" / "run.learner-0.rrd")
    assert learner_chunks["/learner/loss/td"][1] == {"wall_time", "learner_step"}
    assert "/actors/success_rate" in learner_chunks
    assert any(k.startswith("/viewport") for k in learner_chunks)  # the blueprint


def test_probe_marks_the_expert_action_beside_the_greedy_one(tmp_path):
    axes = level_axes(ActionGrid("6dof"))
    values = [np.arange(8.0), np.arange(16.0), np.arange(7.0), np.arange(7.0)]
    img, _, labels = level_charts(values, np.array([7, 15, 6, 6]), axes, expert=np.array([2, 15, 6, 6]))
    white = np.all(img == EXPERT_RGB, axis=-1)
    assert white[CHART_LABEL : CHART_LABEL + CHART_H].any() and not white[CHART_LABEL + CHART_H :].any()
    assert "; expert 45 (Q 2);" in labels[0] and "chosen 12 (Q 15); expert 12 (Q 15)" in labels[1]
    cfg = VizConfig(enabled=True, save=str(tmp_path / "run.rrd"))
    viz = Viz(cfg, "r", "learner", grid=ActionGrid("6dof"))
    hm = np.zeros((90, 90), np.float32)
    viz.log_probe(hm, [hm, *values], np.array([1, 2, 7, 15, 6, 6]), np.array([1, 3, 2, 15, 6, 6]), 40)
    viz.close()
    chunks = recording_chunks(tmp_path / "run.learner-0.rrd")
    for entity in ("heightmap", "q1", "q1/labels", "levels", "levels/labels", "summary"):
        assert chunks[f"/learner/probe/{entity}"] == (1, {"wall_time", "learner_step"}), entity


def test_fcn_q1_shows_the_chosen_rotation_and_xyt_has_one_level(tmp_path):
    cfg = VizConfig(enabled=True, save=str(tmp_path / "run.rrd"), actors=1)
    viz = Viz(cfg, "r", "actor", 0)
    hm = np.zeros((90, 90), np.float32)
    q1 = np.zeros((8, 90, 90), np.float32)
    q1[5, 10, 20] = 1.0
    viz.log_step(hm, np.zeros((1, 24, 24), np.float32), [q1, np.arange(8.0)], np.array([10, 20, 5]))
    viz.close()
    chunks = recording_chunks(tmp_path / "run.actor-0.rrd")
    assert chunks["/actor/0/q1"][0] == 1 and chunks["/actor/0/levels"][0] == 1


def test_disabled_for_unsampled_actor_and_missing_sink():
    assert not Viz(VizConfig(enabled=True, save="x.rrd", actors=1), "r", "actor", 3).enabled
    off = Viz(VizConfig(), "r", "actor", 0)
    assert not off.wants_episode(0)
    off.log_step(np.zeros((90, 90)), np.zeros((1, 24, 24)), [np.zeros((90, 90))], np.zeros(3))
    off.close()
    with pytest.raises(ValueError, match="viz.connect"):
        Viz(VizConfig(enabled=True), "r", "learner", 0)


def test_close_does_not_wait_on_a_viewer_that_is_gone(tmp_path):
    import time

    from conftest import free_port

    viz = Viz(VizConfig(enabled=True, connect=f"rerun+http://127.0.0.1:{free_port()}/proxy"), "r", "learner")
    viz.log_curves({"learner/loss/td": 1.0}, learner_step=1)
    t0 = time.monotonic()
    viz.close()
    assert time.monotonic() - t0 < 5.0


def test_a_role_streams_many_rows_per_chunk_to_a_viewer(tmp_path):
    """Over gRPC Rerun flushes every 8 ms by default, one chunk per logged row; the roles batch for
    ``FLUSH_SECONDS`` instead, so a browser that opens late has far fewer chunks to take in."""
    import time

    from conftest import free_port

    from common.ops.webviewer import rerun_binary

    rerun = rerun_binary()  # the executable itself: stopping the `rerun` wrapper script would orphan it
    port, saved = free_port(), tmp_path / "served.rrd"
    server = subprocess.Popen(
        [rerun, "--serve-grpc", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        time.sleep(2.0)
        viz = Viz(VizConfig(enabled=True, connect=f"rerun+http://127.0.0.1:{port}/proxy"), "batch", "learner")
        for step in range(60):  # a learner's curves at 60 steps/s for a second
            viz.log_curves({"learner/loss/td": 1.0 / (step + 1), "learner/td_error": 0.5}, learner_step=step)
            time.sleep(1 / 60)
        viz.close()
        time.sleep(1.0)
    finally:
        server.terminate()
        server.wait()
    stats = subprocess.run([rerun, "rrd", "stats", str(saved)], capture_output=True, text=True, timeout=120)
    assert stats.returncode == 0, stats.stderr
    chunks = dict(re.findall(r"^(/learner/\S+): (\d+)$", stats.stdout, re.M))
    assert chunk_rows(saved)["/learner/loss/td"] == 60
    assert set(chunks) == {"/learner/loss/td", "/learner/td_error"}, stats.stdout
    assert all(int(n) <= 3 for n in chunks.values()), f"60 rows per entity arrived as {chunks} chunks"


def chunk_rows(path: Path) -> dict[str, int]:
    return {entity: rows for entity, (rows, _) in recording_chunks(path).items()}
