"""``asrse3 replay --config C [--set a.b=c ...] [--expert FILE]``: run the replay service in this process, and
the replay's check of a run's config before ``asrse3 train`` starts it."""

from __future__ import annotations

from pathlib import Path

from common.cli import command, load_args_config, role_parser
from common.config import Config
from common.dataset import DatasetError
from common.rundir import RunDir


def check_config(cfg: Config, run_dir: RunDir) -> None:
    """Refuse an expert dataset that is missing or was recorded for another task, action space or image size."""
    from common.dataset import scan_dataset
    from common.wire import WireSpec
    from replay.service import check_dataset_header

    path = cfg.replay.expert_path
    if not path:
        return
    if not Path(path).is_file():
        raise DatasetError(
            f"expert dataset '{path}' does not exist; make it with "
            f"`asrse3 expert --task {cfg.env.task} --action-space {cfg.env.action_space} --out FILE`"
        )
    check_dataset_header(scan_dataset(path).header, WireSpec.from_config(cfg), path, cfg.env.task)


@command("asrse3 replay")
def replay_main(argv: list[str] | None = None) -> int:
    from common.runtime import run_role
    from replay.service import ReplayService

    ap = role_parser(
        "asrse3 replay",
        "run the replay service",
        run_dir_help="run folder; the segment logs go to <run dir>/replay unless replay.storage_dir is set",
    )
    ap.add_argument("--expert", default="", help="expert dataset file to load (overrides replay.expert_path)")
    args = ap.parse_args(argv)
    cfg = load_args_config(args)
    run_dir = RunDir.for_config(cfg, args.run_dir)
    return run_role(
        lambda stop: ReplayService(cfg, expert_path=args.expert, run_dir=run_dir, stop=stop), args.json
    )
