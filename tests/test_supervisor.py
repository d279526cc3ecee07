"""The one-host supervisor numbers actor incarnations by the rule of actors started without it
(``common.identity.next_incarnation``), so ``asrse3 train`` continuing a cluster run's folder starts its
actors as newer incarnations, which the replay (newest incarnation per actor) takes, not as stale ones."""

import sys
import time

from conftest import tiny_config

from common.identity import next_incarnation
from common.ops.supervisor import Supervisor
from common.rundir import RunDir

# stands in for `asrse3 actor`: prints the arguments the supervisor adds to the actor's command line
PRINT_ARGS = [sys.executable, "-c", "import sys; print(' '.join(sys.argv[1:]))"]


def _start_actor(supervisor: Supervisor) -> tuple[int, str]:
    """Start actor 0 through the supervisor; its incarnation and the arguments the process received."""
    actor = supervisor.actors[0]
    actor.argv = PRINT_ARGS
    supervisor._start(actor)
    assert actor.proc is not None and actor.proc.wait(30) == 0
    return actor.incarnation, actor.log_path.read_text().strip().splitlines()[-1]


def test_actors_continue_a_cluster_runs_incarnations(tmp_path):
    run_dir = RunDir(tmp_path / "run")
    # a cluster actor 0 (`--incarnation auto`) ran in this folder on a host whose clock is 10 min ahead
    cluster = next_incarnation(0, run_dir.root, now_ms=int(time.time() * 1000) + 600_000)
    supervisor = Supervisor(tiny_config("actor.count=1"), run_dir, 7447, 0, 1.0, False)
    first, args = _start_actor(supervisor)
    assert first > cluster, "the continued run's actor would be stale to the replay"
    assert args == f"--incarnation {first}"
    assert run_dir.actor_incarnation(0).read_text().strip() == str(first), "recorded for the next start"
    # a restart (or the next rerun) is newer again, and an actor started by hand after it newer still
    second, args = _start_actor(supervisor)
    assert second > first and args == f"--incarnation {second}"
    assert next_incarnation(0, run_dir.root) > second
    log = supervisor.actors[0].log_path.read_text()
    assert f"start actor-0 incarnation {first} " in log and f"start actor-0 incarnation {second} " in log
