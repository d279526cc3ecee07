"""``asrse3 experiment`` (common/ops/experiment.py): every experiment YAML plans into valid run configs at full and
reduced scale, bad input is refused naming it, and the report computes the seeds' mean and spread from real
episode-record files (common.episodes.EpisodeLog) into the figure and the table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.config import ConfigError, load_config
from common.episodes import EpisodeLog, EpisodeRecord
from common.ops.experiment import EXPERIMENTS_DIR, experiment_main, load_experiment, plan, report
from common.rundir import RunDir
from learner.checkpoint import read_header

NAMES = sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.yaml"))


def test_the_three_figures_are_there():
    assert {"fig5-dqn", "table1a-sdqfd", "fig7-6dof"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_every_experiment_plans_valid_runs_at_full_and_reduced_scale(name):
    exp = load_experiment(name)
    full, small = plan(exp, 1.0), plan(exp, 0.01)
    assert len(full) == len(exp.tasks) * len(exp.algorithms) * len(exp.seeds) == len(small)
    assert len({r.name for r in full}) == len(full)
    for big, little in zip(full, small, strict=True):
        cfg, reduced = (
            load_config(big.algorithm.config, list(big.overrides)),
            load_config(little.algorithm.config, list(little.overrides)),
        )
        assert cfg.env.task == big.task and cfg.run.seed == big.seed
        selfplay = big.algorithm.selfplay  # False: expert-only training, then evaluation (no episodes)
        assert big.episodes == (exp.episodes if selfplay else 0)
        assert little.episodes == (max(1, round(exp.episodes * 0.01)) if selfplay else 0)
        assert reduced.learner.pretrain_steps == round(cfg.learner.pretrain_steps * 0.01)
        assert reduced.model.width == max(cfg.model.width * 0.01, exp.min_width)
        assert (big.expert > 0) == (little.expert > 0)
    known = {a.name for a in exp.algorithms}
    for kind in ("values", "notes"):
        for alg, per_task in exp.paper.get(kind, {}).items():
            assert alg in known and set(per_task) <= set(exp.tasks), (kind, alg)


def test_fig5_is_the_papers_dqn_comparison():
    exp = load_experiment("fig5-dqn")
    assert exp.tasks == ["2s", "4s", "h2"] and len(exp.seeds) == 4
    for run in plan(exp, 1.0)[:: len(exp.seeds)]:
        cfg = load_config(run.algorithm.config, list(run.overrides))
        assert run.expert == 0 and cfg.learner.pretrain_steps == 0 and cfg.replay.expert_fraction == 0
        assert cfg.agent.action_mask == "objects" and cfg.env.action_space == "xyt"
        assert (cfg.actor.epsilon_start, cfg.actor.epsilon_end, cfg.actor.epsilon_episodes) == (
            0.5,
            0.0,
            20000,
        )
    algs = {
        load_config(a.config).agent.algorithm + "/" + load_config(a.config).model.architecture
        for a in exp.algorithms
    }
    assert algs == {"dqn/asrse3", "dqn/fcn", "ddpg/asrse3"}


def test_bad_input_is_refused_naming_it(capsys):
    with pytest.raises(ConfigError, match="no experiment 'nope'"):
        load_experiment("nope")
    with pytest.raises(ConfigError, match="--scale"):
        plan(load_experiment("fig5-dqn"), 2.0)
    assert experiment_main(["fig5-dqn", "--tasks", "9s", "--plan"]) == 2
    assert "unknown task ['9s']" in capsys.readouterr().err


def _records(path, successes: list[int]) -> None:
    log = EpisodeLog(path)
    log.append(
        [
            EpisodeRecord("0", 0, i, 1, 10 * i, float(s), 2, bool(s), "" if s else "step cap", 1000.0 + i)
            for i, s in enumerate(successes)
        ]
    )
    log.close()


def test_report_mean_and_spread_over_seeds_from_episode_records(tmp_path):
    exp = load_experiment("fig5-dqn")
    exp.tasks, exp.seeds = ["2s"], [0, 1]
    exp.algorithms = exp.algorithms[:2]
    runs = plan(exp, 0.01)  # window 10
    rng = np.random.default_rng(0)
    results = []
    for run in runs:
        p = 0.8 if run.algorithm.name == "asrse3-dqn" else 0.3
        n = 40 if run.seed == 0 else 30  # curves are cut to the shortest seed
        succ = (rng.random(n) < p).astype(int).tolist()
        (tmp_path / "runs" / run.name).mkdir(parents=True)
        _records(RunDir(tmp_path / "runs" / run.name).episodes, succ)
        results.append(
            {
                "task": "2s",
                "algorithm": run.algorithm.name,
                "seed": run.seed,
                "episodes": n,
                "train_s": 60.0,
                "eval": {"success_rate": p},
                "_last10": np.mean(succ[20:30]),
            }
        )
    figure = report(exp, runs, results, tmp_path, 0.01)
    assert figure.stat().st_size > 10_000
    table = (tmp_path / "table.md").read_text()
    for alg in ("asrse3-dqn", "fcn-dqn"):
        finals = [r["_last10"] for r in results if r["algorithm"] == alg]
        label = next(a.label for a in exp.algorithms if a.name == alg)
        row = next(ln for ln in table.splitlines() if f"| {label} |" in ln)
        assert f"{np.mean(finals):.3f} ± {np.std(finals):.3f}" in row, row
    assert "solves nearly all" in table  # the paper's reading of Fig. 5 as the reference
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["scale"] == 0.01 and len(saved["runs"]) == 4


def test_table1a_bc_trains_expert_only_for_the_papers_steps_then_is_evaluated(capsys):
    """Appendix E: BC is trained 50k steps on the expert transitions and tested for 1000 episodes; the other
    algorithms pretrain 10k steps and then play 50k self-play episodes."""
    exp = load_experiment("table1a-sdqfd")
    assert exp.eval_episodes == 1000
    for run in plan(exp, 1.0):
        bc = load_config(run.algorithm.config, list(run.overrides)).agent.algorithm == "bc"
        assert (run.episodes, run.pretrain_steps) == ((0, 50000) if bc else (50000, 10000)), run.name
        assert run.expert == 50000
    assert experiment_main(["table1a-sdqfd", "--plan", "--tasks", "h4", "--seeds", "0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    bc_lines = [ln for ln in lines if "-bc-" in ln]
    assert len(bc_lines) == 2 and all("expert-only, then eval, pretrain 50000" in ln for ln in bc_lines)
    assert all("episodes 50000, pretrain 10000" in ln for ln in lines if "-bc-" not in ln)


def test_vanilla_dqn_presets_start_learning_after_the_authors_training_offset():
    """The authors' code trains once the buffer holds ``training_offset`` = 1000 transitions: the Fig. 5 presets'
    replay.min_size, scaled with the episode budget by --scale (never below a batch)."""
    exp = load_experiment("fig5-dqn")
    for scale, offset in ((1.0, 1000), (0.05, 50), (0.01, 32)):
        for run in plan(exp, scale)[:: len(exp.seeds)]:
            assert load_config(run.algorithm.config, list(run.overrides)).replay.min_size == offset, (
                scale,
                run,
            )
    table1a = plan(load_experiment("table1a-sdqfd"), 1.0)
    assert {load_config(r.algorithm.config, list(r.overrides)).replay.min_size for r in table1a} == {32}


@pytest.mark.slow
@pytest.mark.filterwarnings("error::UserWarning")  # its figure has no curve: it says so, legend-less
def test_an_expert_only_arm_pretrains_and_is_evaluated_without_self_play(tmp_path):
    """A ``selfplay: false`` arm end to end with real commands: expert data, ``asrse3 pretrain`` for its steps,
    ``asrse3 eval``; no self-play episode is played (no episodes.csv) and the checkpoint holds its steps."""
    yaml_path = tmp_path / "bc.yaml"
    yaml_path.write_text(
        "title: BC only\ntasks: [2s]\nseeds: [0]\nepisodes: 100\nexpert_transitions: 200\neval_episodes: 10\n"
        "algorithms:\n  - {name: bc, config: deploy/configs/paper-xyt.yaml, set: [agent.algorithm=bc],"
        " pretrain_steps: 20, selfplay: false}\n"
    )
    out = tmp_path / "out"
    sets = ["model.size=compact", "model.width=0.125", "learner.device=cpu", "learner.batch_size=8"]
    args = [str(yaml_path), "--out", str(out), *[a for s in sets for a in ("--set", s)]]
    assert experiment_main(args) == 0
    run_dir = RunDir(out / "runs" / "bc-2s-bc-s0")
    result = json.loads((run_dir.root / "result.json").read_text())
    assert result["episodes"] == 0 and result["eval"]["episodes"] == 10
    assert not run_dir.episodes.exists()
    assert read_header(run_dir.checkpoint).counters["step"] == 20
