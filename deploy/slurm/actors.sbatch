#!/usr/bin/env bash
#SBATCH --job-name=asrse3-actors
#SBATCH --output=asrse3-actors-%A_%a.out
# More actors for a run that asrse3.sbatch is running (docs/cluster.md). They connect to the router named in
# the run folder's config.yaml, so they can join and leave at any time (scancel ends them; their data is
# acknowledged or resent by the outbox). Submit from the repository root (or set ASRSE3_HOME):
#
#   sbatch --array=0-3 --ntasks=16 deploy/slurm/actors.sbatch --run-dir /shared/runs/5h1 --first-id 1000
#
# Actor ids: first-id + array index * tasks per array job + task rank (SLURM_PROCID); choose --first-id
# above the main job's --actors so that the ids never meet. The actors stop when the main job stops.
set -uo pipefail

die() {
  echo "actors.sbatch: $*" >&2
  exit 2
}
run_dir="" first=1000
while [ $# -gt 0 ]; do
  case $1 in
    --run-dir) run_dir=$2 ;;
    --first-id) first=$2 ;;
    *) die "unknown option '$1' (--run-dir D [--first-id N])" ;;
  esac
  shift 2 || die "option '$1' needs a value"
done
export ASRSE3_HOME=${ASRSE3_HOME:-${SLURM_SUBMIT_DIR:-$PWD}}
[ -n "$run_dir" ] && [ -f "$run_dir/config.yaml" ] || die "--run-dir must be the folder of a running asrse3.sbatch job"
[ -x "$ASRSE3_HOME/.venv/bin/asrse3" ] || die "$ASRSE3_HOME/.venv/bin/asrse3 is missing: submit from the repository root"
export ASRSE3_RUN_DIR=$(cd "$run_dir" && pwd)
export ASRSE3_ACTOR_ID_BASE=$((first + ${SLURM_ARRAY_TASK_ID:-0} * ${SLURM_NTASKS:-1}))
stopfile=$ASRSE3_RUN_DIR/slurm/stop
echo "actors.sbatch: job $SLURM_JOB_ID, actors $ASRSE3_ACTOR_ID_BASE..$((ASRSE3_ACTOR_ID_BASE + ${SLURM_NTASKS:-1} - 1)) for $ASRSE3_RUN_DIR"

joined=$ASRSE3_RUN_DIR/slurm/joined/$SLURM_JOB_ID # asrse3.sbatch stops these actors before its learner
mkdir -p "${joined%/*}" && touch "$joined"
trap 'rm -f "$joined"' EXIT
srun -n "${SLURM_NTASKS:-1}" --kill-on-bad-exit=0 --job-name=actors "$ASRSE3_HOME/deploy/slurm/role.sh" actor &
step_pid=$!
# SIGTERM to srun itself would make it kill the step; scancel --signal reaches the actors, which flush and exit
trap 'scancel --signal=TERM "$SLURM_JOB_ID"' TERM INT
stopping_since=""
while kill -0 "$step_pid" 2>/dev/null; do
  # asrse3.sbatch stops joined actors itself; if it could not (it was killed), stop them 30 s after its stop
  if [ -e "$stopfile" ]; then
    stopping_since=${stopping_since:-$SECONDS}
    if [ $((SECONDS - stopping_since)) -ge 30 ]; then
      scancel --signal=TERM "$SLURM_JOB_ID"
      break
    fi
  fi
  sleep 5 &
  wait $! 2>/dev/null
done
wait "$step_pid"
