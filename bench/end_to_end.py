"""End to end on this host: `asrse3 train` with 1 and 2 actors for a fixed wall time each.

Reports, per actor count: env steps/s summed over the actors, episodes/s, learner steps/s, samples/s,
weight versions reached, policy lag, the success rate, when self-play began (after pretraining), the
replay's samples per insert, and how long the actors were held and the learner waited. Writes the
success-over-wall-time curve of the largest run as a PNG and a table (one row per minute), and everything
as JSON in bench/out/.

    python bench/end_to_end.py --minutes 5 --actors 1 2 [--config deploy/configs/default.yaml]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

from report import OUT, print_machine, write_json

from common.cli import add_config_args
from common.rundir import RunDir

ROOT = Path(__file__).resolve().parents[1]


def expert_dataset(config: str, transitions: int) -> Path:
    from common.config import load_config

    cfg = load_config(config)
    path = ROOT / "data" / f"{cfg.env.task}-{cfg.env.action_space}-{transitions}.expert"
    path.parent.mkdir(exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "common.cli",
        "expert",
        "--config",
        config,
        "--transitions",
        str(transitions),
    ]
    subprocess.run([*cmd, "--workers", "2", "--seed", "0", "--out", str(path)], check=True, cwd=ROOT)
    return path


def run(config: str, expert: Path, actors: int, minutes: float, extra: list[str]) -> dict:
    run_dir = OUT / f"e2e-{actors}actors"
    if run_dir.exists():
        subprocess.run(["rm", "-rf", str(run_dir)], check=True)
    cmd = [sys.executable, "-m", "common.cli", "train", "--config", config, "--expert", str(expert)]
    cmd += ["--actors", str(actors), "--minutes", str(minutes), "--run-dir", str(run_dir), "--json", *extra]
    cmd += ["--set", f"run.name=e2e{actors}"]
    t0 = time.monotonic()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    summary = json.loads(RunDir(run_dir).summary.read_text())
    finals = [json.loads(p.read_text()) for p in sorted(RunDir(run_dir).actors.glob("actor-*.json"))]
    steps = sum(f.get("steps", 0) for f in finals)
    learner, replay = summary["learner"], summary["replay"]
    return {
        "actors": actors,
        "seconds": summary["seconds"],
        "wall_s": round(wall, 1),
        "episodes": summary["episodes"],
        "episodes_per_s": summary["episodes_per_s"],
        "env_steps": steps,
        "env_steps_per_s": steps / summary["seconds"] if summary["seconds"] else 0.0,
        "learner_step": learner.get("step", 0),
        "learner_steps_per_s": learner.get("step", 0) / summary["seconds"] if summary["seconds"] else 0.0,
        "learner_samples_per_s": learner.get("samples_per_s", 0.0),
        "weight_version": learner.get("version", 0),
        "policy_lag": learner.get("policy_lag", 0.0),
        # the curve's clock starts at the first self-play episode, and the run ends just after its last
        "selfplay_from_s": summary["seconds"] - summary["curve"][-1]["wall_s"] if summary["curve"] else None,
        "samples_per_insert": replay.get("samples_per_insert", 0.0),
        "spi_band": replay.get("spi_band"),
        "actor_hold_s": replay.get("actor_hold_s", 0.0),
        "learner_wait_s": replay.get("learner_wait_s", 0.0),
        "success_rate": summary["success_rate"],
        "success_rate_last_100": summary["success_rate_last_100"],
        "curve": summary["curve"],
    }


def plot(result: dict, path: Path) -> list[tuple[float, int, float]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curve = result["curve"]
    xs = [c["wall_s"] / 60 for c in curve]
    ys = [c["success_rate"] for c in curve]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(xs, ys)
    ax.set_xlabel("wall time [min]")
    ax.set_ylabel("success rate (last run.success_window episodes)")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"asrse3 train, 2s, {result['actors']} actors, CPU ({platform.node()})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    rows, minute = [], 1
    for c in curve:
        if c["wall_s"] >= minute * 60:
            rows.append((minute, c["episodes"], c["success_rate"]))
            minute += 1
    if curve:
        rows.append((round(curve[-1]["wall_s"] / 60, 1), curve[-1]["episodes"], curve[-1]["success_rate"]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap)
    ap.set_defaults(config="deploy/configs/default.yaml")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--transitions", type=int, default=2000)
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    info = print_machine()
    expert = expert_dataset(args.config, args.transitions)
    extra = [x for kv in args.set for x in ("--set", kv)]
    results = [run(args.config, expert, n, args.minutes, extra) for n in args.actors]
    print(f"{'actors':>6} {'env steps/s':>11} {'episodes/s':>10} {'learner steps/s':>15} {'samples/s':>9} "
          f"{'version':>7} {'lag':>5} {'success':>7} {'last100':>7} {'selfplay@s':>10} {'spi':>5} {'held s':>6} "
          f"{'waited s':>8}")  # fmt: skip
    for r in results:
        print(f"{r['actors']:>6} {r['env_steps_per_s']:>11.2f} {r['episodes_per_s']:>10.2f} "
              f"{r['learner_steps_per_s']:>15.3f} {r['learner_samples_per_s']:>9.1f} {r['weight_version']:>7} "
              f"{r['policy_lag']:>5.1f} {r['success_rate']:>7.3f} {r['success_rate_last_100']:>7.3f} "
              f"{r['selfplay_from_s'] or 0:>10.0f} {r['samples_per_insert']:>5.2f} {r['actor_hold_s']:>6.0f} "
              f"{r['learner_wait_s']:>8.0f}")  # fmt: skip
    rows = plot(results[-1], OUT / "end_to_end_curve.png")
    print("\nsuccess over wall time (largest run)\n  minute  episodes  success(moving avg)")
    for minute, eps, rate in rows:
        print(f"  {minute:>6}  {eps:>8}  {rate:>17.3f}")
    write_json("end_to_end.json", {"results": results, "table": rows}, info)
    print(f"wrote {OUT / 'end_to_end_curve.png'}")


if __name__ == "__main__":
    main()
