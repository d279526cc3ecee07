#!/usr/bin/env bash
# One asrse3 role inside a Slurm task (started by asrse3.sbatch / actors.sbatch through srun; docs/cluster.md).
#
#   role.sh router|replay|learner|inference|actor
#
# Runs `asrse3 <role>` with the run folder's config and restarts it when it fails, up to ASRSE3_RESTARTS
# times (default 5), until the job is stopping ($ASRSE3_RUN_DIR/slurm/stop exists). A clean exit (0) or
# SIGTERM (forwarded to the role, which flushes / checkpoints) ends the task. Output is appended to
# $ASRSE3_RUN_DIR/logs/<role>.log (actors: actor-<id>.log).
#   actor:   id = ASRSE3_ACTOR_ID_BASE (default 0) + SLURM_PROCID (the task rank), incarnation auto
#            (Unix time in ms, above the last one this id had in the run folder: common/identity.py)
#   inference: id = SLURM_PROCID (servers of one step on the learner's node)
#   learner: --resume <run dir>/learner.ckpt when it exists (a restart or a resubmitted job continues)
#   router:  listens on ASRSE3_ROUTER_ENDPOINT (tcp/<this node's address>:<port>); in the secure profile
#            (ASRSE3_SECURE_DIR, from asrse3.sbatch --secure) as configured in its router.json5 (TLS, ACL)
# In the secure profile each role authenticates as its own user (replay, learner, inference, actor-<id>),
# picked by the role itself; passwords come from files in the run config's transport.security.dir.
set -uo pipefail
role=${1:?usage: role.sh router|replay|learner|inference|actor}
: "${ASRSE3_HOME:?set by asrse3.sbatch}" "${ASRSE3_RUN_DIR:?set by asrse3.sbatch}"
run=$ASRSE3_RUN_DIR
config=$run/config.yaml
budget=${ASRSE3_RESTARTS:-5}
name=$role
case $role in
  router)
    if [ -n "${ASRSE3_SECURE_DIR:-}" ]; then
      args=(--zenoh-config "$ASRSE3_SECURE_DIR/router.json5")
    else
      args=(--listen "${ASRSE3_ROUTER_ENDPOINT:?set by asrse3.sbatch}")
    fi
    ;;
  replay) args=(--config "$config" --run-dir "$run") ;; # its episode records go to <run>/episodes.csv
  learner) args=(--config "$config" --run-dir "$run") ;;
  inference)
    id=${SLURM_PROCID:?inference servers run as srun tasks}
    name=inference-$id
    args=(--config "$config" --run-dir "$run" --id "$id")
    ;;
  actor)
    id=$((${ASRSE3_ACTOR_ID_BASE:-0} + ${SLURM_PROCID:?actors run as srun tasks}))
    name=actor-$id
    args=(--config "$config" --run-dir "$run" --id "$id" --incarnation auto)
    ;;
  *) echo "role.sh: unknown role '$role' (router, replay, learner, inference or actor)" >&2; exit 2 ;;
esac
mkdir -p "$run/logs"
exec >>"$run/logs/$name.log" 2>&1

child=
stopping=0
on_stop() { # forward the first SIGTERM only: a second one would kill the role while it flushes or checkpoints
  [ "$stopping" = 1 ] && return
  stopping=1
  [ -n "$child" ] && kill -TERM "$child" 2>/dev/null
}
trap on_stop TERM INT
trap : USR1 # scancel --signal=USR1 reaches the role itself (a stack dump); this wrapper must not die of it
restarts=0
while :; do
  cmd=("$ASRSE3_HOME/.venv/bin/asrse3" "$role" "${args[@]}")
  if [ "$role" = learner ] && [ -f "$run/learner.ckpt" ]; then
    cmd+=(--resume "$run/learner.ckpt")
  fi
  echo "=== $(date -Is) $name on $(hostname) step ${SLURM_JOB_ID:-?}.${SLURM_STEP_ID:-?} restart $restarts: ${cmd[*]}"
  "${cmd[@]}" &
  child=$!
  wait "$child"
  rc=$?
  while kill -0 "$child" 2>/dev/null; do # a trapped signal interrupts wait; wait for the role itself
    wait "$child"
    rc=$?
  done
  child=
  echo "=== $(date -Is) $name exited with $rc"
  if [ "$rc" = 0 ] || [ "$stopping" = 1 ] || [ -e "$run/slurm/stop" ]; then
    exit "$rc"
  fi
  if [ "$restarts" -ge "$budget" ]; then
    echo "=== $name failed $((restarts + 1)) times; giving up (ASRSE3_RESTARTS=$budget)"
    exit "$rc"
  fi
  restarts=$((restarts + 1))
  sleep 2
done
