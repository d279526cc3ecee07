#!/usr/bin/env bash
# One-host training: sets up .venv, makes (or reuses) the expert dataset of the config's task, then runs
# replay + learner + actors with `asrse3 train`. Usage:
#   deploy/launch_local.sh [--actors N] [--config C] [--viewer] [--minutes M] [--episodes E] [--transitions T]
#                          [other `asrse3 train` options, e.g. --set learner.pretrain_steps=500 or --rerun-save run.rrd]
# --set overrides count for the dataset too: `--set env.task=4s` makes and trains on the 4s dataset; a task with a
# recipe in deploy/configs/tasks/ (h4, imh2, ramp-4h1) trains with it unless --config is given.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
config=""
actors=2
minutes=10
transitions=""
extra=()
sets=()  # the --set overrides: they decide the task and dataset as much as the YAML does
while [ $# -gt 0 ]; do
  case "$1" in
    --actors) actors="$2"; shift 2 ;;
    --config) config="$2"; shift 2 ;;
    --minutes) minutes="$2"; shift 2 ;;
    --transitions) transitions="$2"; shift 2 ;;
    --set) sets+=("--set" "$2"); extra+=("$1" "$2"); shift 2 ;;
    --set=*) sets+=("--set" "${1#--set=}"); extra+=("$1"); shift ;;
    -h|--help) sed -n '2,7p' "$0"; exit 0 ;;
    *) extra+=("$1"); shift ;;
  esac
done
bash deploy/setup_env.sh
py=.venv/bin/python
# task, action space, image size and expert size come from the effective config (YAML + --set), so the
# cached dataset is the run's own: `--set env.task=4s` makes and uses data/4s-xyt-2000.expert. A bad key or
# value stops here with the one line `asrse3 train` prints (common.cli.command), before any dataset is made.
effective_config() {
  "$py" - "$1" "${sets[@]+"${sets[@]}"}" <<'PY'
import sys
from common.cli import command
from common.config import load_config

@command("asrse3 train")
def effective(args: list[str]) -> int:
    c = load_config(args[0], [args[i + 1] for i in range(1, len(args), 2)])
    print(c.env.task, c.env.action_space, c.env.heightmap_size, c.expert.transitions)
    return 0

sys.exit(effective(sys.argv[1:]))
PY
}
# Without --config a task's recipe (deploy/configs/tasks/<task>.yaml, measured on this 2-core CPU) replaces
# default.yaml when one exists for the task the --set overrides name; --set still wins over the recipe.
if [ -z "$config" ]; then
  config=deploy/configs/default.yaml
  effective="$(effective_config "$config")" || exit $?
  read -r task _ <<<"$effective"
  if [ -f "deploy/configs/tasks/$task.yaml" ]; then
    config="deploy/configs/tasks/$task.yaml"
    echo "launch_local: task $task: the recipe $config" >&2
  fi
fi
effective="$(effective_config "$config")" || exit $?
read -r task space size n_default <<<"$effective"
transitions="${transitions:-$n_default}"
mkdir -p data
suffix=""
[ "$size" = 90 ] || suffix="-hm${size}"
expert="data/${task}-${space}-${transitions}${suffix}.expert"
echo "launch_local: task $task, action space $space: expert dataset $expert (generated once, then reused)" >&2
"$py" -m common.cli expert --config "$config" "${sets[@]+"${sets[@]}"}" --task "$task" --action-space "$space" \
  --transitions "$transitions" --workers 2 --seed 0 --out "$expert"
"$py" - "$expert" "$task" "$space" "$size" <<'PY'
import sys
from common.dataset import scan_dataset
path, want = sys.argv[1], dict(zip(("task", "action_space", "heightmap_size"), sys.argv[2:]))
header = scan_dataset(path).header
bad = [f"{k} {header.get(k)!r} (run: {v})" for k, v in want.items() if str(header.get(k)) != v]
if bad:
    sys.exit(f"launch_local: {path} was made for another run: {', '.join(bad)}; delete it or pass --transitions")
PY
exec "$py" -m common.cli train --config "$config" --actors "$actors" --minutes "$minutes" --expert "$expert" \
  "${extra[@]+"${extra[@]}"}"
