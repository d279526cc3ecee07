"""deploy/slurm's secure path with central inference, on one host without Slurm: prepare_run.py writes the run
config of `asrse3.sbatch --secure DIR --inference 1`, and role.sh starts router (router.json5: TLS, ACL),
replay, learner, one inference server and one remote-mode actor from it, none told its Zenoh user. The run
must train through the policy (inference answers with advancing weights versions, the actor plays episodes
with them), every role must exit 0 on SIGTERM, and no password may reach a log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from common.config import load_config
from common.ops.certs import certs_main
from common.security import ENV_PASSWORD, ENV_PASSWORD_FILE, ENV_USER, for_role
from common.statkeys import ActorStat
from common.wire import decode_stats

RUN = "launch"
ROLES = ("router", "replay", "learner", "inference", "actor")


def _prepare(tmp_path: Path, port: int, expert: Path) -> Path:
    secrets, run = tmp_path / "secrets", tmp_path / "run"
    listen = f"tls/127.0.0.1:{port}"
    assert certs_main(["--out", str(secrets), "--actors", "1", "--run", RUN, "--listen", listen]) == 0
    sets = [f"run.name={RUN}", "learner.pretrain_steps=10", "learner.weights_every=5", "replay.min_size=8"]
    argv = [sys.executable, str(ROOT / "deploy/slurm/prepare_run.py"), "--run-dir", str(run),
            "--router", f"tls/localhost:{port}", "--secure", str(secrets), "--actors", "1", "--inference", "1",
            "--config", str(ROOT / "deploy/configs/default.yaml"), "--expert", str(expert)]  # fmt: skip
    made = subprocess.run([*argv, *(a for s in sets for a in ("--set", s))], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    (run / "slurm").mkdir()
    return run


def _start(run: Path, secrets: Path) -> dict[str, subprocess.Popen]:
    env = {k: v for k, v in os.environ.items() if k not in (ENV_USER, ENV_PASSWORD, ENV_PASSWORD_FILE)}
    env |= {"ASRSE3_HOME": str(ROOT), "ASRSE3_RUN_DIR": str(run), "ASRSE3_SECURE_DIR": str(secrets)}
    env |= {"SLURM_PROCID": "0", "ASRSE3_RESTARTS": "0"}  # a role that fails is a failure here
    procs = {}
    for role in ROLES:
        procs[role] = subprocess.Popen(["bash", str(ROOT / "deploy/slurm/role.sh"), role], env=env)
        if role == "router":
            time.sleep(2.0)
    return procs


def _watch(run: Path, procs: dict[str, subprocess.Popen], seconds: float) -> dict[str, dict]:
    """The operator's view (its own user, from the run config): the latest stats of inference and actor,
    until the inference server answered with self-play weights and the actor finished episodes."""
    from common.transport import open_session

    cfg = load_config(run / "config.yaml")
    latest: dict[str, dict] = {}

    def on_stats(sample) -> None:  # noqa: ANN001 - a zenoh sample
        st = decode_stats(sample.payload.to_bytes())
        if st.role == "actor" and ActorStat.SUCCESS in st.data:
            latest["episodes"] = {"n": latest.get("episodes", {}).get("n", 0) + 1}
        latest[st.role] = st.data

    session = open_session(for_role(cfg.transport, "operator"))
    sub = session.declare_subscriber(f"asrse3/{RUN}/stats/**", on_stats)
    try:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and all(p.poll() is None for p in procs.values()):
            inf = latest.get("inference", {})
            if inf.get("policy_version", 0) >= 2 and latest.get("episodes", {}).get("n", 0) >= 2:
                break
            time.sleep(1.0)
    finally:
        sub.undeclare()
        session.close()
    return latest


@pytest.mark.slow
def test_secure_slurm_roles_with_an_inference_server_train(tmp_path, expert_file):
    port = free_port()
    run = _prepare(tmp_path, port, expert_file)
    cfg = load_config(run / "config.yaml")
    assert (
        cfg.transport.security.enabled and cfg.actor.inference == "remote" and not cfg.transport.security.user
    )
    procs = _start(run, tmp_path / "secrets")
    try:
        latest = _watch(run, procs, seconds=240)
    finally:
        (run / "slurm" / "stop").touch()
        for role in reversed(ROLES):
            procs[role].send_signal(signal.SIGTERM)
            if role == "actor":
                procs[role].wait(timeout=60)  # actors flush before the others go
        codes = {role: p.wait(timeout=90) for role, p in procs.items()}
    logs = {p.name: p.read_text() for p in (run / "logs").glob("*.log")}
    tail = "\n".join(f"--- {name}\n{text[-1500:]}" for name, text in logs.items())
    assert codes == dict.fromkeys(ROLES, 0), tail
    assert latest.get("inference", {}).get("policy_version", 0) >= 2, (latest, tail)
    assert latest.get("episodes", {}).get("n", 0) >= 2, (latest, tail)
    served = json.loads((run / "inference-0.json").read_text())
    assert served["requests"] >= 2 and served["bad_requests"] == 0  # answered with actions (no_weights apart)
    assert served["policy_version"] >= 2
    for user in ("replay", "learner", "inference", "actor-0", "operator"):
        password = (tmp_path / "secrets" / f"{user}.password").read_text().strip()
        assert not any(password in text for text in logs.values()), user
    assert set(logs) == {"router.log", "replay.log", "learner.log", "inference-0.log", "actor-0.log"}
