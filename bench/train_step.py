"""Seconds per training step (``Agent.update``, batch 32) per algorithm × representation × size × precision.

Prints a table with the FCN/ASRSE3 ratio per algorithm (paper Table 1b: SDQfD 1.094 vs 0.173 s, DQN 0.357 vs
0.149, BC 0.854 vs 0.123 on an RTX 2080Ti), the FLOPs of one step (``torch.utils.flop_counter``) and the
achieved FLOP/s against a matmul peak measured in the same run; writes JSON to ``bench/out/``.

    python bench/train_step.py                       # quick CPU subset (x-y-θ, compact, width 0.125)
    python bench/train_step.py --device cuda --all   # every combination on a GPU
    python bench/train_step.py --reprs asrse3-xyt,fcn-xyt --algos sdqfd --sizes paper --width 1
    python bench/train_step.py --algos sdqfd --reprs asrse3-xyt --width 0.25 --set model.canvas=128

``--threads 0`` (the default) takes the learner's own rule (``learner.optim.learner_threads`` with the actors
not playing, as in pretraining: every core of this process).

Timings taken on a shared machine are noisy; compare ratios from one run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from report import OUT, print_machine, write_json
from torch.utils.flop_counter import FlopCounterMode

from common.actions import grid_from_config
from common.config import Config, load_config
from common.transition import TransitionBatch, in_hand_channels
from learner.agent import Agent
from learner.networks import parameter_count
from learner.optim import learner_threads

ALGOS = ("sdqfd", "dqfd", "adet", "dqn", "bc")
REPRS = ("asrse3-xyt", "asrse3-6dof", "fcn-xyt")
SIZES = ("paper", "compact")


def synthetic_batch(cfg: Config, b: int, rng: np.random.Generator) -> TransitionBatch:
    """Heightmaps with a few blocks, random grid actions, half expert; enough to exercise every code path."""
    grid = grid_from_config(cfg.env)
    c = in_hand_channels(cfg.env.action_space)

    def heightmaps() -> np.ndarray:
        hm = np.zeros((b, grid.size, grid.size), np.float32)
        for i in range(b):
            for _ in range(3):
                r, col = rng.integers(0, grid.size - 10, 2)
                hm[i, r : r + 10, col : col + 10] += 0.03
        return hm

    return TransitionBatch(
        heightmap=heightmaps(),
        in_hand=rng.random((b, c, 24, 24)).astype(np.float32),
        holding=rng.random(b) < 0.5,
        action=np.stack([rng.integers(0, n, b) for n in grid.sizes], axis=1),
        reward=(rng.random(b) < 0.2).astype(np.float32),
        done=rng.random(b) < 0.2,
        next_heightmap=heightmaps(),
        next_in_hand=rng.random((b, c, 24, 24)).astype(np.float32),
        next_holding=rng.random(b) < 0.5,
        step_left=np.full(b, 5, np.int64),
        expert=np.arange(b) < b // 2,
    )


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_peak(device: torch.device, dtype: torch.dtype, n: int) -> float:
    """FLOP/s of a square n×n matmul, best of a few runs."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    best = float("inf")
    for _ in range(5):
        _sync(device)
        t = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best


def bench_one(
    overrides: list[str], batch_size: int, warmup: int, steps: int, every_rotation: bool = False
) -> dict:
    """Time ``Agent.update``; ``every_rotation`` times the FCN's baseline path (the U-Net on all eight θ copies
    of every row) instead of the stored θ's copy alone on the rows no imitation term reads."""
    cfg = load_config(None, overrides)
    agent = Agent(cfg)
    if every_rotation:
        agent.fcn_partial_maps = False
    batch = synthetic_batch(cfg, batch_size, np.random.default_rng(0))
    for _ in range(warmup):
        agent.update(batch)
    with FlopCounterMode(display=False) as counter:
        agent.update(batch)
    flops = counter.get_total_flops()
    times = []
    for _ in range(steps):
        _sync(agent.device)
        t = time.perf_counter()
        agent.update(batch)
        _sync(agent.device)
        times.append(time.perf_counter() - t)
    sec = float(np.median(times))
    return {
        "seconds_per_step": sec,
        "seconds_min": float(min(times)),
        "flops_per_step": int(flops),
        "achieved_flops": flops / sec,
        "parameters": parameter_count(agent.nets),
        "device": agent.device.type,
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line with the defaults that depend on the device filled in and every list checked."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--device", choices=("cpu", "cuda"), default="cuda" if torch.cuda.is_available() else "cpu"
    )
    p.add_argument("--all", action="store_true", help="every algorithm, representation and size")
    p.add_argument("--algos", default="", help=f"comma list of {','.join(ALGOS)}")
    p.add_argument("--reprs", default="", help=f"comma list of {','.join(REPRS)}")
    p.add_argument("--sizes", default="", help=f"comma list of {','.join(SIZES)}")
    p.add_argument("--precisions", default="fp32,bf16")
    p.add_argument(
        "--width", type=float, default=0.0, help="channel multiplier (default 1 on CUDA, 0.125 on CPU)"
    )
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--warmup", type=int, default=0, help="default 3 on CUDA, 1 on CPU")
    p.add_argument("--steps", type=int, default=0, help="timed steps (default 10 on CUDA, 2 on CPU)")
    p.add_argument(
        "--threads", type=int, default=0, help="torch intra-op threads (0: the learner's pretraining rule)"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)"
    )
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)
    cuda = args.device == "cuda"
    if cuda and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device here")
    quick = not cuda and not args.all
    args.algos = args.algos.split(",") if args.algos else (("sdqfd", "dqn", "bc") if quick else ALGOS)
    args.reprs = args.reprs.split(",") if args.reprs else (("asrse3-xyt", "fcn-xyt") if quick else REPRS)
    args.sizes = args.sizes.split(",") if args.sizes else (("compact",) if quick else SIZES)
    args.precisions = args.precisions.split(",")
    args.width = args.width or (1.0 if cuda else 0.125)
    args.warmup = args.warmup or (3 if cuda else 1)
    args.steps = args.steps or (10 if cuda else 2)
    for name, values, allowed in (
        ("--algos", args.algos, ALGOS),
        ("--reprs", args.reprs, REPRS),
        ("--sizes", args.sizes, SIZES),
        ("--precisions", args.precisions, ("fp32", "bf16")),
    ):
        bad = [v for v in values if v not in allowed]
        if bad:
            p.error(f"{name}: unknown {bad}, choose from {allowed}")
    return args


def bench_grid(args: argparse.Namespace, peaks: dict[str, float]) -> list[dict]:
    """One timed row per precision × size × algorithm × representation, printed as it finishes."""
    rows = []
    for prec in args.precisions:
        for size in args.sizes:
            for algo in args.algos:
                for rep in args.reprs:
                    arch, space = rep.split("-")
                    if arch == "fcn" and size != args.sizes[0]:
                        continue  # the FCN has no q2..q5 heads: its size setting changes nothing
                    overrides = [
                        f"model.architecture={arch}",
                        f"env.action_space={space}",
                        f"model.size={size}",
                        f"model.width={args.width}",
                        f"agent.algorithm={algo}",
                        f"learner.device={args.device}",
                        f"learner.precision={prec}",
                        f"learner.batch_size={args.batch}",
                        *args.set,
                    ]
                    # the FCN also times its eight-θ baseline path in the same run
                    variants = [(rep, False)] + ([("fcn-xyt-8θ", True)] if rep == "fcn-xyt" else [])
                    for label, every_rotation in variants:
                        r = bench_one(overrides, args.batch, args.warmup, args.steps, every_rotation)
                        r.update(repr=label, size=size, algo=algo, precision=prec, width=args.width)
                        r["fraction_of_peak"] = r["achieved_flops"] / peaks[prec]
                        rows.append(r)
                        print(
                            f"{label:<12} {size:<8} {algo:<6} {prec:<5} {r['seconds_per_step']:>9.4f} "
                            f"{r['flops_per_step'] / 1e9:>9.1f} {r['achieved_flops'] / 1e12:>8.3f} "
                            f"{100 * r['fraction_of_peak']:>5.1f}%",
                            flush=True,
                        )
    return rows


def fcn_ratios(rows: list[dict], fcn_size: str) -> list[dict]:
    """FCN over ASRSE3 (x-y-θ) seconds per step for each algorithm, size and precision measured both ways."""
    by_key = {(r["repr"], r["size"], r["algo"], r["precision"]): r for r in rows}
    ratios = []
    for (rep, size, algo, prec), r in by_key.items():
        fcn = by_key.get(("fcn-xyt", fcn_size, algo, prec))
        if rep == "asrse3-xyt" and fcn is not None:
            ratio = fcn["seconds_per_step"] / r["seconds_per_step"]
            ratios.append({"algo": algo, "size": size, "precision": prec, "fcn_over_asrse3": ratio})
    return ratios


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    threads = args.threads or learner_threads(load_config(None, args.set), actors_busy=False)
    torch.set_num_threads(threads)
    info = print_machine()
    n = 4096 if args.device == "cuda" else 1024
    peaks = {}
    for prec in args.precisions:
        dtype = torch.bfloat16 if prec == "bf16" else torch.float32
        peaks[prec] = matmul_peak(torch.device(args.device), dtype, n)
    print("# matmul peak " + ", ".join(f"{k} {v / 1e12:.2f} TFLOP/s" for k, v in peaks.items()))
    print(
        f"# batch {args.batch}, width {args.width}, warmup {args.warmup}, timed steps {args.steps} (median), "
        f"{threads} threads, overrides {args.set}"
    )
    print(
        f"{'repr':<12} {'size':<8} {'algo':<6} {'prec':<5} {'s/step':>9} {'GFLOP':>9} {'TFLOP/s':>8} {'%peak':>6}"
    )
    rows = bench_grid(args, peaks)
    ratios = fcn_ratios(rows, args.sizes[0])
    if ratios:
        print("# FCN / ASRSE3 (x-y-θ) seconds per step; paper Table 1b: SDQfD 6.3, DQN 2.4, BC 6.9")
        for q in ratios:
            print(f"  {q['algo']:<6} {q['size']:<8} {q['precision']:<5} {q['fcn_over_asrse3']:.2f}")
    path = Path(args.out) / f"train_step-{args.device}-{time.strftime('%Y%m%d-%H%M%S')}.json"
    result = {"matmul_peak_flops": peaks, "batch": args.batch, "threads": threads, "overrides": args.set}
    write_json(path, result | {"rows": rows, "ratios": ratios}, info)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
