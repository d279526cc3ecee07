"""The metrics recorder turns a real stats stream (loopback Zenoh) into TensorBoard event files and a CSV that
the tensorboard package reads back, and a second recorder on the same folder continues them."""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from common.config import TransportConfig
from common.keys import Keys
from common.ops.metrics import CSV_NAME, MAX_SCALARS, MetricsRecorder, flatten, subscribe
from common.rundir import RunDir
from common.transport import DataPublisher, open_session
from common.wire import encode_stats

RUN = "metrics-test"


def _scalars(directory: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(directory), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _rows(directory: Path) -> list[dict[str, str]]:
    with open(directory / CSV_NAME, newline="") as f:
        return list(csv.DictReader(f))


def _probe(pub: DataPublisher, recorder: MetricsRecorder, role: str, ident: str) -> None:
    """Empty stats (no points) until one arrives: a put right after matching can still be lost."""
    deadline = time.monotonic() + 10.0
    while recorder.messages == 0 and time.monotonic() < deadline:
        pub.put(encode_stats(role, ident, {}))
        time.sleep(0.2)
    assert recorder.messages > 0


def _stream(port: int, directory: Path, messages: list[tuple[str, str, dict]]) -> MetricsRecorder:
    """A recorder on a listening session; a second session publishes ``messages`` as roles do."""
    hub = open_session(TransportConfig(listen=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    peer = open_session(TransportConfig(connect=[f"tcp/127.0.0.1:{port}"], shared_memory=False))
    keys = Keys(RUN)
    recorder = MetricsRecorder(directory, window=2, flush_seconds=0.2)
    sub = subscribe(hub, keys, recorder)
    pubs = {}
    try:
        for role, ident, data in messages:  # one at a time: puts on different keys may overtake each other
            if (role, ident) not in pubs:
                pubs[role, ident] = DataPublisher(peer, keys.stats(role, ident), block=True)
                assert pubs[role, ident].wait_matched(10.0)
                _probe(pubs[role, ident], recorder, role, ident)
            before, deadline = recorder.points, time.monotonic() + 10.0
            pubs[role, ident].put(encode_stats(role, ident, data))
            while recorder.points == before and time.monotonic() < deadline:
                time.sleep(0.02)
    finally:
        for pub in pubs.values():
            pub.close()
        sub.undeclare()
        peer.close()
        hub.close()
    recorder.close()
    return recorder


def _episode(success: bool, version: int) -> dict:
    return {"success": success, "length": 2, "reward": float(success), "policy_version": version,
            "episode": 0, "incarnation": 0, "task": "2s", "invalid_reason": None}  # fmt: skip


LEARNER = {"step": 10, "version": 3, "phase": "selfplay", "loss": 0.5, "loss_td/q1": 0.25, "td_error": 0.1,
           "q_pred/q1": 0.7, "steps_per_s": 2.0, "policy_lag": 1.0}  # fmt: skip
REPLAY = {"sizes": {"expert": 100, "selfplay": 4}, "insert_rate": 3.0, "samples_per_insert": 8.0,
          "rejected": {}, "log_records": [100, 4]}  # fmt: skip


def test_stream_to_tensorboard_and_csv_then_continue(tmp_path, port):
    out = tmp_path / "metrics"
    first = [("learner", "0", LEARNER), ("replay", "0", REPLAY), ("actor", "0", _episode(True, 2)),
             ("actor", "1", _episode(False, 1)), ("actor", "0", _episode(True, 3))]  # fmt: skip
    rec = _stream(port, out, first)
    assert rec.episodes == 3
    tb = _scalars(out)
    assert tb["learner/loss"] == [(10, 0.5)] and tb["learner/loss_td/q1"] == [(10, 0.25)]
    assert tb["learner/td_error"][0][0] == 10 and tb["debug/learner/q_pred/q1"][0][1] > 0.69
    assert tb["replay/sizes/selfplay"] == [(10, 4.0)] and tb["replay/samples_per_insert"] == [(10, 8.0)]
    assert [s for s, _ in tb["actor/success"]] == [1, 2, 3]
    assert [v for _, v in tb["actor/success_rate"]] == [1.0, 0.5, 0.5]  # window 2
    assert tb["debug/actor/weight_lag"] == [(1, 1.0), (2, 2.0), (3, 0.0)]
    assert "actor/task" not in tb and "learner/phase" not in tb and "actor/episode" not in tb
    rows = _rows(out)
    assert {r["tag"] for r in rows} >= {
        t.removeprefix("debug/") for t in tb
    }  # TensorBoard: internals under debug/
    assert sum(r["tag"] == "actor/success" for r in rows) == 3

    # a continued run (a new recorder on the same folder) appends: episodes count on, rows and events add up
    second = [("actor", "0", _episode(True, 3)), ("learner", "0", LEARNER | {"step": 20, "loss": 0.4})]
    rec = _stream(port, out, second)
    assert rec.episodes == 4
    tb2 = _scalars(out)
    assert tb2["learner/loss"] == [(10, 0.5), (20, pytest.approx(0.4))]
    assert [s for s, _ in tb2["actor/success"]] == [1, 2, 3, 4]
    assert tb2["actor/success_rate"][-1] == (4, 1.0)  # the window carried over: last two were successes
    assert len(list(out.glob("events.out.tfevents.*"))) == 2
    rows2 = _rows(out)
    assert rows2[: len(rows)] == rows and len(rows2) > len(rows)
    assert open(out / CSV_NAME).read().count("wall_time") == 1  # one header


def test_hostile_stats_keep_only_finite_numbers_under_plain_keys():
    data = {"ok": 1, "nan": math.nan, "inf": math.inf, "text": "x", "bad key!": 2.0, "none": None,
            "nested": {"a": {"b": {"c": {"d": 1.0}}, "e": True}}, 5: 1.0, "list": [1, "x", 2.5]}  # fmt: skip
    out = flatten(data)
    assert out == {"ok": 1.0, "nested/a/e": 1.0, "list/0": 1.0, "list/2": 2.5}
    assert len(flatten({f"k{i}": i for i in range(10 * MAX_SCALARS)})) == MAX_SCALARS
    assert flatten({"a/b": 1.0, "a//b": 2.0, "/a": 3.0}) == {"a/b": 1.0}


def test_recorder_restarts_counting_when_state_is_corrupt(tmp_path):
    out = tmp_path / "metrics"
    rec = MetricsRecorder(out, flush_seconds=0.0)
    rec.on_stats("actor", "0", time.time(), _episode(True, 0))
    rec.close()
    (out / "state.json").write_text("{not json")
    rec = MetricsRecorder(out)
    assert rec.episodes == 0
    rec.on_stats("actor", "0", time.time(), _episode(False, 0))
    rec.close()
    assert [s for s, _ in _scalars(out)["actor/success"]] == [1, 1]


@pytest.mark.slow
def test_short_run_and_its_continuation_leave_metrics_plots_and_recordings(tmp_path, expert_file):
    """A real ``asrse3 train`` (replay, learner, one actor) recording Rerun into its run folder, run twice."""
    import subprocess

    from conftest import ROOT, train_command
    from test_viz import recording_chunks

    from common.ops.plot import FIGURES

    run = RunDir(tmp_path / "run")
    sets = ("run.name=ci-metrics", "learner.pretrain_steps=4", "learner.batch_size=8", "viz.every=2")
    cmd = train_command(
        run.root, expert_file, "--actors", "1", "--episodes", "4", "--json", "--rerun-save", sets=sets
    )
    runs = []
    for _ in range(2):
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        tb, rows = _scalars(run.metrics), _rows(run.metrics)
        runs.append((tb, rows, json.loads(run.summary.read_text())))
        for name in FIGURES:
            assert (run.metrics / name).stat().st_size > 10_000
    (tb1, rows1, s1), (tb2, rows2, _) = runs
    for tag in ("learner/loss", "learner/td_error", "learner/steps_per_s", "replay/insert_rate",
                "replay/sizes/selfplay", "actor/success_rate", "actor/length", "debug/actor/weight_lag"):  # fmt: skip
        assert tag in tb1, (tag, sorted(tb1))
    assert len(tb1["actor/success"]) >= 4 and len(tb2["actor/success"]) >= len(tb1["actor/success"]) + 4
    assert tb2["learner/loss"][-1][0] > tb1["learner/loss"][-1][0]  # the learner step went on
    assert rows2[: len(rows1)] == rows1 and len(rows2) > len(rows1)
    assert len(list(run.metrics.glob("events.out.tfevents.*"))) == 2
    recordings = sorted(p.name for p in run.recordings.glob("*.rrd"))
    assert {"ci-metrics.actor-0.rrd", "ci-metrics.learner-0.rrd", "ci-metrics.supervisor-0.rrd"} <= set(
        recordings
    )
    actor = recording_chunks(run.recordings / "ci-metrics.actor-0.rrd")
    steps = actor["/actor/0/in_hand"][0]
    # every 2nd episode logged with all its steps: 2s episodes alternate picks and places, so more images
    # than logged episodes means places are there too
    assert steps > len([e for e in range(s1["episodes"]) if e % 2 == 0]) and actor["/actor/0/q1"][0] == steps
    assert actor["/actor/0/in_hand"][1] == {"wall_time"} and "/actor/0/levels" in actor
    supervisor = recording_chunks(run.recordings / "ci-metrics.supervisor-0.rrd")
    assert "wall_time" in supervisor["/actors/success_rate"][1] and "/actors/episode_length" in supervisor


def test_stats_callback_never_flushes_the_owner_loop_does(tmp_path):
    """``on_stats`` runs in a Zenoh callback: it must not touch the disk; ``flush_if_due`` (the loop) does."""
    out = tmp_path / "metrics"
    rec = MetricsRecorder(out, flush_seconds=0.0)
    rec.on_stats("actor", "0", time.time(), _episode(True, 0))
    assert not (out / "state.json").exists(), "the callback wrote the state file"
    rec.flush_if_due()
    assert json.loads((out / "state.json").read_text())["episodes"] == 1
    rec.close()
