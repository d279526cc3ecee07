#!/usr/bin/env bash
#SBATCH --job-name=asrse3
#SBATCH --output=asrse3-%j.out
#SBATCH --signal=B:TERM@120
# One asrse3 run on a Slurm allocation (docs/cluster.md). Submit from the repository root (or set
# ASRSE3_HOME to it; every node must see it and the run folder at the same paths):
#
#   # a GPU node for router + replay + learner, and CPU nodes for the actors (a heterogeneous job):
#   sbatch --nodes=1 --gres=gpu:1 --cpus-per-task=8 : --nodes=4 --ntasks=64 \
#       deploy/slurm/asrse3.sbatch --run-dir /shared/runs/5h1 --config deploy/configs/paper-xyt.yaml
#   # or any plain allocation: the services on its first node, the actors on all its tasks:
#   sbatch --nodes=2 --ntasks=16 deploy/slurm/asrse3.sbatch --run-dir /shared/runs/2s --config C
#
# Options (after the script name): --run-dir D (required), --config C (first submission), --expert F,
# --actors N (default: the tasks of the actor component), --minutes M (budget; 0: until the actors'
# episodes, the learner's steps, scancel or the time limit), --port P (router, default 7447), --set K=V,
# --inference N (inference servers beside the learner, on its GPU; N > 0 makes the actors remote; default 0),
# --secure DIR (the secure profile, docs/security.md: DIR from `asrse3 certs` on shared storage, with the
# router node's name or address as --router-host; the router then runs DIR/router.json5, TLS only).
# Resubmitting with the same --run-dir continues the run. Restarts: ASRSE3_RESTARTS per role (default 5).
set -uo pipefail

die() {
  echo "asrse3.sbatch: $*" >&2
  exit 2
}
run_dir="" config="" expert="" actors="" minutes=0 port=7447 sets=() inference=0 secure=""
while [ $# -gt 0 ]; do
  case $1 in
    --run-dir) run_dir=$2 ;;
    --config) config=$2 ;;
    --expert) expert=$2 ;;
    --actors) actors=$2 ;;
    --minutes) minutes=$2 ;;
    --port) port=$2 ;;
    --set) sets+=(--set "$2") ;;
    --inference) inference=$2 ;;
    --secure) secure=$2 ;;
    *) die "unknown option '$1' (see the header of this script)" ;;
  esac
  shift 2 || die "option '$1' needs a value"
done
[ -n "$run_dir" ] || die "--run-dir D is required (a folder every node shares)"
export ASRSE3_HOME=${ASRSE3_HOME:-${SLURM_SUBMIT_DIR:-$PWD}}
[ -x "$ASRSE3_HOME/.venv/bin/asrse3" ] ||
  die "$ASRSE3_HOME/.venv/bin/asrse3 is missing: submit from the repository root after bash deploy/setup_env.sh, or set ASRSE3_HOME"
here=$ASRSE3_HOME/deploy/slurm
mkdir -p "$run_dir" && export ASRSE3_RUN_DIR=$(cd "$run_dir" && pwd)

# Where things run: component 0 of a heterogeneous job (or the first node) holds router, replay and learner.
if [ -n "${SLURM_HET_SIZE:-}" ]; then
  svc=(--het-group=0) act=(--het-group=1)
  head=$(scontrol show hostnames "$SLURM_JOB_NODELIST_HET_GROUP_0" | head -n1)
  tasks=${SLURM_NTASKS_HET_GROUP_1:-1}
else
  svc=() act=()
  head=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n1)
  tasks=${SLURM_NTASKS:-1}
fi
actors=${actors:-$tasks}
over=()
[ "$actors" -gt "$tasks" ] && over=(--overcommit)
addr=${ASRSE3_ROUTER_ADDR:-$(scontrol show node "$head" | sed -n 's/.*NodeAddr=\([^ ]*\).*/\1/p')}
scheme=tcp
if [ -n "$secure" ]; then
  [ -d "$secure" ] || die "--secure $secure is not a folder (make it with asrse3 certs, docs/security.md)"
  export ASRSE3_SECURE_DIR=$(cd "$secure" && pwd) # role.sh starts the router with its router.json5
  scheme=tls
fi
export ASRSE3_ROUTER_ENDPOINT=$scheme/${addr:-$head}:$port
opts=(--run-dir "$ASRSE3_RUN_DIR" --router "$ASRSE3_ROUTER_ENDPOINT" --inference "$inference" "${sets[@]}")
[ -n "$secure" ] && opts+=(--secure "$ASRSE3_SECURE_DIR" --actors "$actors")
[ -n "$config" ] && opts+=(--config "$config")
[ -n "$expert" ] && opts+=(--expert "$expert")
expert=$("$ASRSE3_HOME/.venv/bin/python" "$here/prepare_run.py" "${opts[@]}") || die "no run config written"
mkdir -p "$ASRSE3_RUN_DIR/logs" "$ASRSE3_RUN_DIR/slurm"
stopfile=$ASRSE3_RUN_DIR/slurm/stop
rm -f "$stopfile"
echo "asrse3.sbatch: job $SLURM_JOB_ID, run $ASRSE3_RUN_DIR, router $ASRSE3_ROUTER_ENDPOINT on $head, $actors actors, $inference inference servers"

if [ ! -f "$expert" ]; then
  echo "asrse3.sbatch: making the expert dataset $expert"
  srun "${svc[@]}" --overlap -N1 -n1 -w "$head" --job-name=expert "$ASRSE3_HOME/.venv/bin/asrse3" expert \
    --config "$ASRSE3_RUN_DIR/config.yaml" --out "$expert" --workers "${SLURM_CPUS_ON_NODE:-1}" ||
    die "the expert dataset could not be made; see the output above"
fi

service() { # service ROLE: one task on the head node, restarted inside its task by role.sh
  srun "${svc[@]}" --overlap -N1 -n1 -w "$head" --kill-on-bad-exit=0 --job-name="$1" "$here/role.sh" "$1" &
}
service router
for _ in $(seq 120); do # the other roles are clients of the router: start them once it listens
  timeout 1 bash -c "exec 3<>/dev/tcp/${addr:-$head}/$port" 2>/dev/null && break
  sleep 0.5
done
service replay
replay_pid=$!
service learner
learner_pid=$!
inference_pid=""
if [ "$inference" -gt 0 ]; then # one step of N servers on the learner's node (its GPU); ids = task ranks
  srun "${svc[@]}" --overlap -N1 -n "$inference" --overcommit -w "$head" --kill-on-bad-exit=0 \
    --job-name=inference "$here/role.sh" inference &
  inference_pid=$!
fi

actors_step() { # one step of N actor tasks; a step that dies (scancel, node failure) is started again
  local tries=0 rc
  while :; do
    srun "${act[@]}" --overlap -n "$actors" "${over[@]}" --distribution=cyclic --kill-on-bad-exit=0 \
      --job-name=actors "$here/role.sh" actor
    rc=$?
    [ "$rc" = 0 ] || [ -e "$stopfile" ] && return "$rc"
    tries=$((tries + 1))
    if [ "$tries" -gt "${ASRSE3_RESTARTS:-5}" ]; then
      echo "asrse3.sbatch: the actors step failed $tries times (last exit $rc); giving up"
      return "$rc"
    fi
    echo "asrse3.sbatch: the actors step ended with $rc; starting it again ($tries/${ASRSE3_RESTARTS:-5})"
    sleep 2
  done
}
actors_step &
actors_pid=$!

reason="" failed=0
trap 'reason=${reason:-"signalled (scancel or the time limit)"}' TERM INT
start=$SECONDS
ended() { # ended PID: true when the step's loop is over (then its exit status is in $rc)
  kill -0 "$1" 2>/dev/null && return 1
  wait "$1"
  rc=$?
}
while [ -z "$reason" ]; do
  sleep 2 &
  wait $! 2>/dev/null
  if [ "$minutes" != 0 ] && [ $((SECONDS - start)) -ge "$(awk -v m="$minutes" 'BEGIN { print int(m * 60) }')" ]; then
    reason="time budget reached ($minutes min)"
  elif ended "$actors_pid"; then
    reason="actors finished (exit $rc)" failed=$rc
  elif ended "$learner_pid"; then
    reason="learner finished (exit $rc)" failed=$rc
  elif ended "$replay_pid"; then
    reason="replay ended (exit $rc)" failed=1
  elif [ -n "$inference_pid" ] && ended "$inference_pid"; then
    reason="inference ended (exit $rc)" failed=1
  fi
done
echo "asrse3.sbatch: stopping: $reason"

stop_step() { # stop_step NAME [SECONDS]: SIGTERM to the step's tasks, up to 60 s to finish, then scancel
  local step grace=${2:-60}
  step=$(squeue -h -s -j "$SLURM_JOB_ID" -o "%i %j" | awk -v n="$1" '$2 == n { print $1 }')
  [ -n "$step" ] || return 0
  scancel --signal=TERM "$step"
  for _ in $(seq $((grace * 2))); do
    squeue -h -s -j "$SLURM_JOB_ID" -o "%i" | grep -qx "$step" || return 0
    sleep 0.5
  done
  echo "asrse3.sbatch: step $1 ($step) ignored SIGTERM for $grace s; cancelling it"
  scancel "$step"
}
stop_joined() { # SIGTERM to the actors of actors.sbatch jobs that joined this run; up to 60 s to flush
  local jobs
  jobs=$(ls "$ASRSE3_RUN_DIR/slurm/joined" 2>/dev/null | paste -sd,)
  [ -n "$jobs" ] || return 0
  scancel --signal=TERM $(echo "$jobs" | tr , ' ')
  for _ in $(seq 120); do
    [ -z "$(squeue -h -j "$jobs" -o %i 2>/dev/null)" ] && return 0
    sleep 0.5
  done
}
touch "$stopfile"
stop_step actors # actors flush first, the learner checkpoints, then the rest
stop_joined
stop_step inference 15 # it holds no state
stop_step learner
stop_step replay
stop_step router 15 # it holds no state and exits within 6 s (bounded close); 15 s is only a fallback
wait
echo "$reason" >"$stopfile"
echo "asrse3.sbatch: stopped: $reason; logs in $ASRSE3_RUN_DIR/logs"
[ "$failed" = 0 ]
