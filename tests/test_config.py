"""Typed config: YAML + overrides, unknown keys and bad types are errors naming the key."""

import pytest

from common.config import ConfigError, config_from_dict, load_config


def test_defaults_follow_method():
    cfg = load_config()
    assert cfg.learner.lr == 5e-5 and cfg.learner.batch_size == 32 and cfg.learner.target_update == 100
    assert cfg.agent.gamma == 0.9 and cfg.agent.margin == 0.1 and cfg.agent.margin_weight == 0.1
    assert cfg.replay.selfplay_capacity == 100_000 and cfg.replay.expert_fraction == 0.5


def test_yaml_and_overrides(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("env:\n  task: 4s\n  workspace_x: [0.3, 0.6]\nlearner:\n  lr: 1.0e-4\n")
    cfg = load_config(
        path,
        [
            "env.action_space=6dof",
            "learner.batch_size=8",
            "transport.connect=[tcp/1.2.3.4:7447]",
            "agent.margin=1e-2",
        ],
    )
    assert cfg.env.task == "4s" and cfg.env.workspace_x == (0.3, 0.6)
    assert cfg.env.action_space == "6dof" and cfg.learner.batch_size == 8 and cfg.learner.lr == 1e-4
    assert cfg.transport.connect == ["tcp/1.2.3.4:7447"] and cfg.agent.margin == 0.01
    assert config_from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["learner.lrr=1"], "learner.lrr"),
        (["nosuch.key=1"], "nosuch"),
        (["learner.batch_size=abc"], "learner.batch_size"),
        (["learner.lr=fast"], "learner.lr"),
        (["learner.batch_size=1.5"], "learner.batch_size"),
        (["env.action_space=7dof"], "env.action_space"),
        (["env.workspace_x=[1]"], "env.workspace_x"),
        (["model.architecture=fcn", "env.action_space=6dof"], "model.architecture"),
        (["env.theta_bins=1"], "env.theta_bins"),
        (["env.theta_bins=361"], "env.theta_bins"),
        (["model.architecture=fcn", "env.theta_bins=16"], "env.theta_bins"),
        (["noequals"], "noequals"),
    ],
)
def test_errors_name_the_key(overrides, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        load_config(None, overrides)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "list.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(bad)


def test_every_shipped_config_loads_and_a_task_recipe_is_for_its_task():
    from conftest import ROOT

    configs = sorted((ROOT / "deploy/configs").rglob("*.yaml"))
    assert len(configs) >= 8
    for path in configs:
        cfg = load_config(str(path), [])
        if path.parent.name == "tasks":  # launch_local.sh picks tasks/<task>.yaml by the task's name
            assert (cfg.env.task, cfg.run.name) == (path.stem, path.stem), path
