"""``asrse3 render``: a task's scene (perspective RGB) and heightmap side by side in one PNG."""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from actor.env.env import make  # noqa: E402
from actor.env.tasks import TASK_NAMES  # noqa: E402


def render_scene(task: str, seed: int, out: str, goal: bool = False, action_space: str = "xyt") -> None:
    """Reset ``task`` (the goal structure with ``goal``) and write the RGB view and heightmap to ``out``."""
    env = make(task, action_space=action_space, seed=seed)
    try:
        obs = env.reset_goal() if goal else env.reset()
        rgb = env.world.render_rgb(640, 480)
    finally:
        env.close()
    cfg = env.cfg
    fig, (ax_rgb, ax_hm) = plt.subplots(1, 2, figsize=(11, 4.4), gridspec_kw={"width_ratios": [4, 3.4]})
    ax_rgb.imshow(rgb)
    ax_rgb.set_title(f"{task}, seed {seed}" + (" (goal)" if goal else ""))
    ax_rgb.axis("off")
    extent = (cfg.workspace_y[0], cfg.workspace_y[1], cfg.workspace_x[1], cfg.workspace_x[0])
    im = ax_hm.imshow(obs.heightmap * 100.0, cmap="viridis", extent=extent, vmin=0.0)
    ax_hm.set_title("heightmap (rows = x, columns = y)")
    ax_hm.set_xlabel("y [m]")
    ax_hm.set_ylabel("x [m]")
    fig.colorbar(im, ax=ax_hm, label="height [cm]")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(allow_abbrev=False, prog="asrse3 render", description=__doc__)
    parser.add_argument("--task", default="4s", choices=TASK_NAMES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="scene.png")
    parser.add_argument("--goal", action="store_true", help="show the goal structure (deconstruction start)")
    parser.add_argument("--action-space", default="xyt", choices=("xyt", "6dof"))
    args = parser.parse_args(argv)
    render_scene(args.task, args.seed, args.out, args.goal, args.action_space)
    print(f"wrote {args.out}")
    return 0
