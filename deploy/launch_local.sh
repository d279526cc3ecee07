#!/usr/bin/env bash
# One-host training: sets up .venv, makes (or reuses) the expert dataset of the config's task, then runs
# replay + learner + actors with `asrse3 train`. Usage:
#   deploy/launch_local.sh [--actors N] [--config C] [--viewer] [--minutes M] [--episodes E] [--transitions T]
#                          [other `asrse3 train` options, e.g. --set learner.pretrain_steps=500 or --rerun-save run.rrd]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
config=deploy/configs/default.yaml
actors=2
minutes=10
transitions=""
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) actors="$2"; shift 2 ;;
    --config) config="$2"; shift 2 ;;
    --minutes) minutes="$2"; shift 2 ;;
    --transitions) transitions="$2"; shift 2 ;;
    -h|--help) sed -n '2,5p' "$0"; exit 0 ;;
    *) extra+=("$1"); shift ;;
  esac
done
bash deploy/setup_env.sh
py=.venv/bin/python
# task, action space and expert size come from the config, so the cached dataset matches the run
read -r task space n_default < <("$py" -c "
from common.config import load_config
c = load_config('$config')
print(c.env.task, c.env.action_space, c.expert.transitions)")
transitions="${transitions:-$n_default}"
mkdir -p data
expert="data/${task}-${space}-${transitions}.expert"
echo "launch_local: expert dataset $expert (generated once, then reused)" >&2
"$py" -m common.cli expert --config "$config" --task "$task" --action-space "$space" --transitions "$transitions" \
  --workers 2 --seed 0 --out "$expert"
exec "$py" -m common.cli train --config "$config" --actors "$actors" --minutes "$minutes" --expert "$expert" \
  "${extra[@]+"${extra[@]}"}"
