"""``asrse3 learner`` against the real ``asrse3 replay`` over Zenoh on loopback.

The test process plays the actors' part: it watches ``weights``, ``stats/learner/0`` and ``alive/learner/0``,
asks ``weights/latest``, publishes self-play transitions and finally a ``control`` stop. Checked: pretraining
batches flow; the learner waits at the end of pretraining while the replay answers *retry* (no self-play data
yet) and trains on once transitions arrive; weights come with growing versions and load into a QActing (the acting networks); a
checkpoint appears in the run folder; losses reach the Rerun recording; a control stop writes a final
checkpoint; ``--resume`` continues the step count and the weight versions.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from conftest import free_port, start_cli

from common.config import TransportConfig, load_config
from common.dataset import read_dataset
from common.keys import Keys
from common.rundir import RunDir
from common.transition import Observation, Transition
from common.transport import DataPublisher, QueueSubscriber, open_session, query_once
from common.wire import decode_stats, decode_weights, encode_control, encode_transition
from learner.agent import QActing
from learner.algorithms import arch_hash
from learner.checkpoint import read_header

PRETRAIN_STEPS = 4


def _wait(
    what: str, condition: Callable[[], bool], procs: list[subprocess.Popen], timeout: float = 90.0
) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(
                    f"{p.args[3]} exited ({p.returncode}) while waiting for {what}: {p.stderr.read()}"
                )
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


class Watcher:
    """Collects the learner's weights and stats messages as they arrive."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.weights_sub = QueueSubscriber(session, keys.weights)
        self.stats_sub = QueueSubscriber(session, keys.stats("learner", 0))
        self.weights: list = []
        self.stats: list[dict] = []

    def poll(self) -> None:
        self.weights += [decode_weights(p) for _, p in self.weights_sub.drain(100)]
        self.stats += [decode_stats(p).data for _, p in self.stats_sub.drain(100)]

    def last_stats(self) -> dict:
        self.poll()
        return self.stats[-1] if self.stats else {}


@pytest.fixture
def setup(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    (tmp_path / "cfg.yaml").write_text(
        f"""
run: {{name: svc, out_dir: {tmp_path}/runs}}
model: {{width: 0.0625}}
learner: {{batch_size: 4, pretrain_steps: {PRETRAIN_STEPS}, weights_every: 2, checkpoint_seconds: 1.0, threads: 1}}
replay: {{min_size: 4, storage_dir: {tmp_path}/replay}}
viz: {{enabled: true, save: {tmp_path}/run.rrd}}
"""
    )
    expert = tmp_path / "expert.ds"
    gen = start_cli("expert", "--task", "2s", "--transitions", "16", "--out", str(expert))
    assert gen.wait(timeout=120) == 0, gen.stderr.read()
    cfg_args = ["--config", str(tmp_path / "cfg.yaml")]
    replay = start_cli(
        "replay", *cfg_args, "--expert", str(expert), "--set", f'transport.listen=["{endpoint}"]'
    )
    session = open_session(TransportConfig(connect=[endpoint]))
    cfg = load_config(tmp_path / "cfg.yaml")
    procs = [replay]
    yield {
        "cfg": cfg,
        "learner_args": [*cfg_args, "--set", f'transport.connect=["{endpoint}"]', "--json"],
        "session": session,
        "keys": Keys(cfg.run.name),
        "expert": expert,
        "run_dir": tmp_path / "runs" / "svc",
        "rrd": tmp_path / "run.learner-0.rrd",
        "procs": procs,
    }
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    session.close()


def _publish_selfplay(session: zenoh.Session, keys: Keys, expert: Path, version: int) -> None:
    _, data = read_dataset(expert)
    pub = DataPublisher(session, keys.transitions("a0"))
    assert pub.wait_matched(30), "the replay does not subscribe to transitions"
    for i in range(len(data)):
        tr = Transition(
            obs=Observation(data.heightmap[i], data.in_hand[i], bool(data.holding[i])),
            action=data.action[i],
            reward=float(data.reward[i]),
            done=bool(data.done[i]),
            next_obs=Observation(data.next_heightmap[i], data.next_in_hand[i], bool(data.next_holding[i])),
            step_left=int(data.step_left[i]),
            expert=False,
        )
        payload = encode_transition(
            tr, actor="a0", incarnation=0, episode=i, t=0, seq=i, policy_version=version
        )
        pub.put(payload)
    pub.close()


def test_learner_service_over_zenoh_with_the_replay(setup):
    cfg, session, keys, procs = setup["cfg"], setup["session"], setup["keys"], setup["procs"]
    watcher = Watcher(session, keys)
    learner = start_cli("learner", *setup["learner_args"])
    procs.append(learner)

    alive = lambda: any(True for _ in session.liveliness().get(keys.alive("learner", 0), timeout=1.0))  # noqa: E731
    _wait("the learner's liveliness token", alive, procs)

    # pretraining: expert batches flow; then the replay says retry (no self-play data) and the learner waits
    _wait("pretraining to finish", lambda: watcher.last_stats().get("step", 0) >= PRETRAIN_STEPS, procs)
    _wait("the replay's retries", lambda: watcher.last_stats().get("replay_retries", 0) > 5, procs)
    held = watcher.last_stats()
    assert held["step"] == PRETRAIN_STEPS and held["phase"] == "selfplay"
    assert "loss_td/q1" in held and "loss_sdqfd/q2" in held and "td_error" in held
    for key in ("steps_per_s", "samples_per_s", "policy_lag", "version"):
        assert key in held

    latest = decode_weights(query_once(session, keys.weights_latest, None, timeout=10.0))
    assert latest.arch == arch_hash(cfg) and latest.step == PRETRAIN_STEPS
    policy = QActing(cfg)
    policy.load_weights(latest.tensors, arch=latest.arch)

    _publish_selfplay(session, keys, setup["expert"], version=latest.version)
    _wait("self-play training", lambda: watcher.last_stats().get("step", 0) >= PRETRAIN_STEPS + 6, procs)
    assert watcher.last_stats()["policy_lag"] >= 0

    ckpt = RunDir(setup["run_dir"]).checkpoint
    _wait("a periodic checkpoint", ckpt.exists, procs)
    assert read_header(ckpt).arch == arch_hash(cfg)

    watcher.poll()
    versions = [w.version for w in watcher.weights]
    assert len(versions) >= 3 and versions == sorted(set(versions)), versions
    assert all(w.arch == arch_hash(cfg) for w in watcher.weights)
    newest = decode_weights(query_once(session, keys.weights_latest, None, timeout=10.0))
    assert newest.version >= versions[-1] > latest.version

    session.put(keys.control, encode_control("stop", target="learner"))
    out, err = learner.communicate(timeout=60)
    assert learner.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["outcome"] == "stopped"
    saved = read_header(ckpt)
    assert saved.counters["step"] == summary["step"] >= PRETRAIN_STEPS + 6
    assert saved.counters["version"] == summary["version"]
    _wait("the liveliness token to vanish", lambda: not alive(), [], timeout=20)
    _assert_losses_recorded(setup["rrd"])

    _assert_resume_continues(setup, watcher, ckpt, summary, procs)


def _assert_losses_recorded(rrd: Path) -> None:
    """The Rerun recording holds the loss curves."""
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    printed = subprocess.run([rerun, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    for entity in ("learner/loss/td/q1", "learner/loss/sdqfd/q2", "learner/loss/total", "learner/td_error"):
        assert entity in printed.stdout


def _assert_resume_continues(setup: dict, watcher: Watcher, ckpt: Path, summary: dict, procs: list) -> None:
    """``--resume``: the step count and the weight versions continue from the stopped learner's."""
    resumed = start_cli("learner", *setup["learner_args"], "--resume", str(ckpt))
    procs.append(resumed)
    _wait(
        "weights from the resumed learner",
        lambda: watcher.poll() or (watcher.weights and watcher.weights[-1].version > summary["version"]),
        [procs[0], resumed],
    )
    first = next(w for w in watcher.weights if w.version > summary["version"])
    assert first.step == summary["step"] and first.version == summary["version"] + 1
    resumed.send_signal(signal.SIGTERM)
    out, err = resumed.communicate(timeout=60)
    assert resumed.returncode == 0, err
    last = json.loads(out.strip().splitlines()[-1])
    assert last["step"] >= summary["step"] and last["outcome"] == "stopped"
