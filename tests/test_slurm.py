"""deploy/slurm on a real one-node Slurm cluster started in a temp folder (munged, slurmctld, slurmd).

The project's batch script runs router, replay, learner and two actors from one run config for a short time
budget; the test cancels the actors step once everything is up and checks that the script started it again,
that episodes were played with weights that advanced at the actors, and that every role stopped cleanly.
CI installs Debian's slurm-wlm and munge (.ci/run); elsewhere the test is skipped when they are missing.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from conftest import ROOT, cli_command, free_port

from common.episodes import read_episodes
from common.rundir import RunDir

pytestmark = pytest.mark.slow

SBIN = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/sbin"])
DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "scancel", "squeue", "scontrol")
BUDGET_MINUTES = 1.5


def _missing() -> list[str]:
    return [d for d in DAEMONS if shutil.which(d, path=SBIN) is None]


def _slurm_conf(d: Path, ports: tuple[int, int]) -> str:
    host = socket.gethostname().split(".")[0]
    return f"""\
ClusterName=asrse3ci
SlurmctldHost={host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket={d}/munge/munge.sock
CredType=cred/munge
SlurmctldPort={ports[0]}
SlurmdPort={ports[1]}
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/log/slurmctld.log
SlurmdLogFile={d}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/builtin
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
InactiveLimit=0
KillWait=10
NodeName={host} NodeAddr=127.0.0.1 CPUs={os.cpu_count()} State=UNKNOWN
PartitionName=ci Nodes={host} Default=YES MaxTime=INFINITE State=UP
"""


def _kill_pidfile(path: Path) -> None:
    try:
        os.kill(int(path.read_text().split()[0]), signal.SIGTERM)
    except (OSError, ValueError, IndexError):
        pass


def _stepds(d: Path) -> list[int]:
    """Pids of the slurmstepd processes of the cluster in ``d`` (they hold its log open)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "comm").read_text().strip() == "slurmstepd":
                if any(str(d) in os.readlink(fd) for fd in (proc / "fd").iterdir()):
                    pids.append(int(proc.name))
        except OSError:
            continue
    return pids


def _stop_cluster(d: Path, pidfiles: list[Path]) -> None:
    """Let the step daemons finish (10 s at most), stop the daemons, then kill any step daemon left."""
    deadline = time.monotonic() + 10
    while _stepds(d) and time.monotonic() < deadline:
        time.sleep(0.5)
    for pidfile in reversed(pidfiles):
        _kill_pidfile(pidfile)
    for pid in _stepds(d):
        os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A one-node cluster of this host; yields the environment its client commands need."""
    missing = _missing()
    if missing or os.geteuid() != 0:
        why = f"missing {', '.join(missing)}" if missing else "slurmd needs root"
        if os.environ.get("CI"):
            pytest.fail(f"Slurm test cannot run in CI: {why} (.ci/run installs slurm-wlm and munge)")
        pytest.skip(f"Slurm not usable here ({why}); apt-get install slurm-wlm munge to run it")
    d = tmp_path_factory.mktemp("slurm")
    for sub in ("state", "spool", "log", "munge"):
        (d / sub).mkdir(mode=0o700)
    key = d / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    conf = d / "slurm.conf"
    conf.write_text(_slurm_conf(d, (free_port(), free_port())))
    env = dict(os.environ, SLURM_CONF=str(conf), PATH=SBIN)
    munge = d / "munge"
    started = []
    try:
        subprocess.run(
            ["munged", f"--key-file={key}", f"--socket={munge}/munge.sock", f"--pid-file={munge}/munged.pid",
             f"--log-file={d}/log/munged.log", f"--seed-file={munge}/seed", "--force"],
            env=env, check=True, timeout=30,
        )  # fmt: skip
        started.append(munge / "munged.pid")
        for daemon in ("slurmctld", "slurmd"):
            subprocess.run([daemon], env=env, check=True, timeout=30)
            started.append(d / f"{daemon}.pid")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            out = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True, text=True)
            if out.stdout.strip() == "idle":
                break
            time.sleep(0.5)
        else:
            logs = "\n".join((d / "log" / f).read_text()[-1500:] for f in ("slurmctld.log", "slurmd.log"))
            pytest.fail(f"the one-node cluster never became idle:\n{logs}")
        yield env
    finally:
        _stop_cluster(d, started)


def _alive(run_dir: Path, want: set[str]) -> dict | None:
    """``asrse3 status`` once every role in ``want`` is alive and has sent its stats, else None (also while the
    router starts)."""
    out = subprocess.run(
        cli_command("status", "--run-dir", str(run_dir), "--seconds", "3", "--json"),
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    if out.returncode != 0:
        assert "Unable to connect" in out.stderr, out.stderr[-2000:]
        return None
    picture = json.loads(out.stdout)
    return picture if want <= set(picture["alive"]) and want <= set(picture["latest"]) else None


def _steps(env: dict, job: str) -> dict[str, str]:
    out = subprocess.run(
        ["squeue", "-h", "-s", "-j", job, "-o", "%i %j"], env=env, capture_output=True, text=True
    )
    return {name: step for step, name in (line.split() for line in out.stdout.splitlines() if line.strip())}


def _job_state(env: dict, job: str) -> dict[str, str]:
    out = subprocess.run(["scontrol", "-o", "show", "job", job], env=env, capture_output=True, text=True)
    return dict(f.split("=", 1) for f in out.stdout.split() if "=" in f)


def _tails(folder: Path) -> str:
    """The end of the job's output and of every role log, for failure messages."""
    files = sorted(folder.glob("job-*.out")) + sorted(folder.glob("run/logs/*.log"))
    return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-1500:]}" for f in files)


def _wait(what: str, check, seconds: float, folder: Path, poll: float = 1.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if value := check():
            return value
        time.sleep(poll)
    pytest.fail(f"timed out after {seconds:.0f} s waiting for {what}\n{_tails(folder)}")


def _left_running(run_dir: Path) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if proc.name.isdigit() and str(RunDir(run_dir).config) in args:
            pids.append(int(proc.name))
    return pids


def test_batch_script_trains_survives_a_cancelled_actor_step_and_stops(slurm, tmp_path):
    run_dir = tmp_path / "run"
    cmd = [
        "sbatch", "--parsable", "--nodes=1", "--ntasks=2", f"--output={tmp_path}/job-%j.out",
        "deploy/slurm/asrse3.sbatch", "--run-dir", str(run_dir), "--config", "deploy/configs/default.yaml",
        "--minutes", str(BUDGET_MINUTES), "--port", str(free_port()),
        "--set", "run.name=ci-slurm", "--set", "model.width=0.125", "--set", "learner.device=cpu",
        "--set", "learner.pretrain_steps=6", "--set", "learner.weights_every=2", "--set", "learner.target_update=4",
        "--set", "learner.batch_size=8", "--set", "replay.min_size=8", "--set", "expert.transitions=64",
    ]  # fmt: skip
    job = subprocess.run(cmd, cwd=ROOT, env=slurm, capture_output=True, text=True, check=True).stdout.strip()
    job = job.split(";")[0]
    out_file = tmp_path / f"job-{job}.out"
    try:
        want = {"replay/0", "learner/0", "actor/0", "actor/1"}
        _wait("config.yaml", RunDir(run_dir).config.is_file, 60, tmp_path, 0.5)
        first = _wait("all roles alive with their stats", lambda: _alive(run_dir, want), 90, tmp_path)
        steps = _steps(slurm, job)
        # a stack dump on demand (docs/cluster.md): the learner writes it to its log and goes on
        subprocess.run(["scancel", "--signal=USR1", steps["learner"]], env=slurm, check=True)
        cancelled = steps["actors"]
        subprocess.run(["scancel", cancelled], env=slurm, check=True)
        restarted = _wait(
            "a new actors step",
            lambda: (s := _steps(slurm, job).get("actors")) != cancelled and s,
            30,
            tmp_path,
            0.5,
        )
        _wait(
            "the job's end",
            lambda: _job_state(slurm, job).get("JobState") in ("COMPLETED", "FAILED"),
            150,
            tmp_path,
        )
    finally:
        if _job_state(slurm, job).get("JobState") in ("RUNNING", "PENDING"):
            subprocess.run(["scancel", job], env=slurm)
    output = out_file.read_text()
    state = _job_state(slurm, job)
    assert (state["JobState"], state["ExitCode"]) == ("COMPLETED", "0:0"), _tails(tmp_path)
    assert (
        "starting it again (1/" in output and f"stopped: time budget reached ({BUDGET_MINUTES} min)" in output
    )
    _check_the_run_after_the_job(RunDir(run_dir), tmp_path, (cancelled, restarted), first)


def _check_the_run_after_the_job(run: RunDir, folder: Path, steps: tuple[str, str], first: dict) -> None:
    """Clean stops of the stateful roles, the actors' incarnations across the cancelled step (``steps``: it
    and the one that replaced it), newer weights than those of the ``first`` status picture, no role left."""
    # every role stopped cleanly: actors flushed, the learner checkpointed, the replay closed its log, the
    # router left within its bounded close (common.ops.router.ROUTER_CLOSE_SECONDS)
    for role in ("router", "replay", "learner", "actor-0", "actor-1"):
        last = run.log(role).read_text().splitlines()[-1]
        assert f"{role} exited with 0" in last, f"{role}: {last}\n{_tails(folder)}"
    learner_log = run.log("learner").read_text()  # the SIGUSR1 dump, not the teardown deadline's
    assert "most recent call first" in learner_log and "still running" not in learner_log, _tails(folder)
    summaries = [json.loads(p.read_text()) for p in run.actors.glob("actor-*.json")]
    assert sorted(s["actor"] for s in summaries) == ["0", "1"], "summaries of the restarted step's actors"
    assert all(s["episodes"] > 0 and s["flushed"] for s in summaries), summaries
    cancelled, restarted = steps
    for ident in ("0", "1"):  # one incarnation killed with the cancelled step, a newer one after the restart
        starts = [line for line in run.log(f"actor-{ident}").read_text().splitlines() if " restart " in line]
        assert [f"step {cancelled} " in starts[0], f"step {restarted} " in starts[-1]] == [True, True], starts
    # versions acted with (or announced by the learner) while the first actors step ran, against the last
    early = min((e["policy_version"] for e in first["episodes"]), default=None)
    early = first["latest"]["learner/0"]["version"] if early is None else early
    assert max(s["policy_version"] for s in summaries) > early, "actors never received newer weights"
    assert run.checkpoint.is_file()
    episodes = read_episodes(run.episodes)  # the replay's records, in the run folder (not the job's cwd)
    assert len(episodes["episode"]) > 0 and set(episodes["actor"].astype(str)) == {"0", "1"}, episodes
    assert not _left_running(run.root), "roles left running after the job"
