"""How often the expert's centre grasp holds its object, by task and grip force.

    python bench/grasp_reliability.py --tasks h4,imh2,4s --grip-forces 5,40 --scenes 30
    python bench/grasp_reliability.py --tasks ramp-4h1 --action-space 6dof --grip-forces 5,15,40

In each scattered construction scene (the state a construction episode starts from, seeds 1000..) every
object's centre grasp (``actor.env.expert.pick_action``: jaws across its narrow side, tilted to its up axis
in 6-DOF) is executed in pybullet from a snapshot and taken back. A grasp counts when the gripper then holds
that object. A learned policy that copies the expert's pick repeats a grasp that closes on nothing from the
same unchanged state, so a grasp that fails here is an episode lost at the step cap. Prints the machine and
a table and writes bench/out/grasp_reliability.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from report import OUT, print_machine, write_json

from actor.env.env import make
from actor.env.expert import pick_action
from common.config import EnvConfig


def grasps(task: str, space: str, grip_force: float, scenes: int) -> dict:
    """Centre grasps of every object in ``scenes`` scattered scenes of ``task``: how many held their object,
    and how many moved another object more than 5 mm."""
    cfg = dataclasses.replace(EnvConfig(), task=task, action_space=space, grip_force=grip_force)
    held = tried = disturbed = 0
    start = time.monotonic()
    for scene in range(scenes):
        env = make(task, space, seed=1000 + scene, config=cfg)
        try:
            env.reset()
            for i, obj in enumerate(env.objects):
                before = np.array([pos for pos, _ in env.object_poses()])
                snap = env.snapshot()
                env.step(pick_action(env, i))
                moved = np.linalg.norm(np.array([pos for pos, _ in env.object_poses()]) - before, axis=1)
                moved[i] = 0.0
                held += env.holding is not None and env.holding.body == obj.body
                disturbed += bool(moved.max() > 0.005)
                tried += 1
                env.restore(snap)
        finally:
            env.close()
    return {
        "task": task,
        "action_space": space,
        "grip_force": grip_force,
        "grasps": tried,
        "held": held,
        "held_share": held / tried,
        "moved_another": disturbed,
        "seconds": time.monotonic() - start,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="h4,imh2,ramp-4h1")
    ap.add_argument("--action-space", default="xyt", choices=("xyt", "6dof"))
    ap.add_argument("--grip-forces", default="5,40", help="N per finger, comma-separated")
    ap.add_argument("--scenes", type=int, default=30)
    args = ap.parse_args()
    info = print_machine()
    rows = [
        grasps(task, args.action_space, float(force), args.scenes)
        for task in args.tasks.split(",")
        for force in args.grip_forces.split(",")
    ]
    print("| task | action space | grip force (N) | centre grasps held | moved another > 5 mm | s |")
    print("|---|---|---:|---|---:|---:|")
    for r in rows:
        print(
            f"| {r['task']} | {r['action_space']} | {r['grip_force']:g} | {r['held']}/{r['grasps']} "
            f"({100 * r['held_share']:.1f} %) | {r['moved_another']} | {r['seconds']:.1f} |"
        )
    write_json(OUT / "grasp_reliability.json", {"args": vars(args), "rows": rows}, info)


if __name__ == "__main__":
    main()
