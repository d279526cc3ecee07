"""deploy/k8s: the overlays render with `kubectl kustomize`, validate against the Kubernetes schemas, and start
the same role commands, flags and run config keys as the Slurm batch script (deploy/slurm)."""

import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
from conftest import ROOT

from common.config import Config, load_config

K8S = ROOT / "deploy" / "k8s"
SLURM = ROOT / "deploy" / "slurm"
ROLES = ("router", "replay", "learner", "actor")
CREDENTIALS = "/etc/asrse3/credentials"
# Keys a launcher sets in the run config; every other key is the run's own (deploy/configs/default.yaml).
DEPLOY_KEYS = {
    "transport.mode",
    "transport.connect",
    "transport.listen",
    "transport.shared_memory",
    "replay.storage_dir",
    "replay.expert_path",
}
# Slurm actors keep their summaries and incarnation records in the shared run folder; pods have none.
ALLOWED_FLAG_DIFFERENCES = {"actor": {"--run-dir"}}


def _render(overlay: str) -> list[dict]:
    if shutil.which("kubectl") is None:
        if os.environ.get("CI"):
            pytest.fail("kubectl is missing in CI (.ci/run installs kubernetes-client)")
        pytest.skip("kubectl not installed (apt-get install kubernetes-client)")
    out = subprocess.run(
        ["kubectl", "kustomize", str(K8S / "overlays" / overlay)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return [d for d in yaml.safe_load_all(out.stdout) if d]


@pytest.fixture(scope="module", params=["cpu", "gpu"])
def rendered(request) -> tuple[str, list[dict]]:
    return request.param, _render(request.param)


def _by_kind(docs: list[dict], kind: str) -> dict[str, dict]:
    return {d["metadata"]["name"]: d for d in docs if d["kind"] == kind}


def _pods(docs: list[dict]) -> dict[str, dict]:
    return {
        d["metadata"]["name"]: d["spec"]["template"]["spec"]
        for d in docs
        if d["kind"] in ("Deployment", "StatefulSet")
    }


def _argv(container: dict) -> list[str]:
    """The command line a container runs; a ``sh -c`` script's ``exec asrse3 ...`` with its ``set --`` args."""
    command = container["command"] + container.get("args", [])
    if command[:2] != ["/bin/sh", "-c"]:
        return command
    lines = [shlex.split(line.replace(";", " ; ")) for line in command[2].splitlines() if line.strip()]
    extra = []
    for ln in lines:
        if "set" in ln:
            rest = ln[ln.index("set") + 2 :]
            extra = rest[: rest.index(";")] if ";" in rest else rest
    (exec_line,) = [ln for ln in lines if ln[:2] == ["exec", "asrse3"]]
    return [t for tok in exec_line[1:] for t in (extra if tok == "$@" else [tok])]


def _flags(argv: list[str]) -> set[str]:
    return {a for a in argv if a.startswith("--")}


def _k8s_commands(docs: list[dict]) -> dict[str, list[str]]:
    out = {}
    for spec in _pods(docs).values():
        for c in spec["containers"]:
            argv = _argv(c)
            assert argv[0] == "asrse3", argv
            out[argv[1]] = argv
    return out


def _slurm_commands(tmp_path: Path) -> dict[str, list[str]]:
    """What deploy/slurm/role.sh runs for each role (with a stand-in asrse3 that records its argv)."""
    home, run = tmp_path / "home", tmp_path / "run"
    (home / ".venv" / "bin").mkdir(parents=True)
    fake = home / ".venv" / "bin" / "asrse3"
    fake.write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$ASRSE3_RUN_DIR/argv"\n')
    fake.chmod(0o755)
    (run / "learner.ckpt").parent.mkdir(parents=True)
    (run / "learner.ckpt").write_bytes(b"")  # so that the learner's --resume shows
    env = dict(
        os.environ, ASRSE3_HOME=str(home), ASRSE3_RUN_DIR=str(run), ASRSE3_ROUTER_ENDPOINT="tcp/node1:7447",
        SLURM_PROCID="1", SLURM_STEP_ID="3", SLURM_JOB_ID="9",
    )  # fmt: skip
    out = {}
    for role in ROLES:
        subprocess.run(["bash", str(SLURM / "role.sh"), role], env=env, check=True, timeout=30)
        out[role] = ["asrse3", *(run / "argv").read_text().splitlines()]
    return out


def test_overlays_validate_against_the_kubernetes_schemas(rendered):
    overlay, docs = rendered
    version = kubernetes_validate.latest_version()
    for doc in docs:
        kubernetes_validate.validate(doc, version, strict=True)
    kinds = sorted((d["kind"], d["metadata"]["name"]) for d in docs)
    assert [k for k, _ in kinds].count("Deployment") == 3 and ("StatefulSet", "asrse3-replay") in kinds
    assert {"asrse3-router", "asrse3-replay"} <= set(_by_kind(docs, "Service"))
    assert set(_by_kind(docs, "PersistentVolumeClaim")) == {"asrse3-learner"}


def test_a_schema_error_is_caught():
    bad = {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "metadata": {"name": "x"},
        "spec": {"replicas": "two"},
    }
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, kubernetes_validate.latest_version(), strict=True)


def test_gpu_only_in_the_gpu_overlay_and_volumes_where_state_lives(rendered):
    overlay, docs = rendered
    pods = _pods(docs)
    gpus = {
        name: c.get("resources", {}).get("limits", {}).get("nvidia.com/gpu")
        for name, spec in pods.items()
        for c in spec["containers"]
    }
    assert gpus == {
        "asrse3-router": None,
        "asrse3-replay": None,
        "asrse3-actor": None,
        "asrse3-learner": 1 if overlay == "gpu" else None,
    }
    cfg = _config(docs)
    replay = _by_kind(docs, "StatefulSet")["asrse3-replay"]
    (claim,) = replay["spec"]["volumeClaimTemplates"]
    mounts = {m["name"]: m["mountPath"] for m in pods["asrse3-replay"]["containers"][0]["volumeMounts"]}
    assert cfg.replay.storage_dir.startswith(mounts[claim["metadata"]["name"]] + "/")
    assert cfg.replay.expert_path.startswith(mounts[claim["metadata"]["name"]] + "/")
    (init,) = pods["asrse3-replay"]["initContainers"]
    assert init["args"][init["args"].index("--out") + 1] == cfg.replay.expert_path
    learner = pods["asrse3-learner"]
    run_dir = _argv(learner["containers"][0])[_argv(learner["containers"][0]).index("--run-dir") + 1]
    volumes = {v["name"]: v for v in learner["volumes"]}
    (mount,) = [m for m in learner["containers"][0]["volumeMounts"] if m["mountPath"] == run_dir]
    assert volumes[mount["name"]]["persistentVolumeClaim"]["claimName"] == "asrse3-learner"
    for name, spec in pods.items():  # every pod reads credentials from files of its own role's Secret
        (vol,) = [v for v in spec["volumes"] if "secret" in v]
        role = name.removeprefix("asrse3-")
        assert vol["secret"]["secretName"] == f"asrse3-credentials-{role}"
        assert any(
            m["mountPath"] == CREDENTIALS and m["name"] == vol["name"]
            for m in spec["containers"][0]["volumeMounts"]
        )


def _config(docs: list[dict]) -> Config:
    """The run config in the rendered ConfigMap, loaded like every role loads it."""
    (cm,) = _by_kind(docs, "ConfigMap").values()
    with tempfile.NamedTemporaryFile("w", suffix=".yaml") as f:
        f.write(cm["data"]["config.yaml"])
        f.flush()
        return load_config(f.name)


def _flat(d: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differing(cfg) -> set[str]:
    default = _flat(load_config(ROOT / "deploy" / "configs" / "default.yaml").to_dict())
    return {k for k, v in _flat(cfg.to_dict()).items() if default[k] != v}


def test_same_role_commands_flags_and_config_keys_as_the_slurm_script(rendered, tmp_path):
    overlay, docs = rendered
    k8s = _k8s_commands(docs)
    slurm = _slurm_commands(tmp_path)
    assert set(k8s) == set(slurm) == set(ROLES)
    for role in ROLES:
        assert _flags(k8s[role]) ^ _flags(slurm[role]) == ALLOWED_FLAG_DIFFERENCES.get(role, set()), role
    assert k8s["actor"][k8s["actor"].index("--incarnation") + 1] == "auto"
    assert slurm["actor"][slurm["actor"].index("--incarnation") + 1] == "auto"
    assert slurm["actor"][slurm["actor"].index("--id") + 1] == "1", "the Slurm task rank"
    assert k8s["actor"][k8s["actor"].index("--id") + 1] == "auto", "a liveliness claim in a Deployment"
    # one run config: the launchers change only the keys they own, and both make every role a router client
    k8s_cfg = _config(docs)
    made = subprocess.run(
        [sys.executable, str(SLURM / "prepare_run.py"), "--run-dir", str(tmp_path / "run2"),
         "--router", "tcp/node1:7447", "--config", str(ROOT / "deploy" / "configs" / "default.yaml")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    slurm_cfg = load_config(tmp_path / "run2" / "config.yaml")
    assert _differing(k8s_cfg) <= DEPLOY_KEYS and _differing(slurm_cfg) <= DEPLOY_KEYS
    assert k8s_cfg.transport.mode == slurm_cfg.transport.mode == "client"
    service = _by_kind(docs, "Service")["asrse3-router"]
    assert k8s_cfg.transport.connect == [f"tcp/asrse3-router:{service['spec']['ports'][0]['port']}"]
    assert k8s["router"][-1].endswith(":7447") and slurm["router"][-1] == "tcp/node1:7447"
    assert slurm_cfg.transport.connect == ["tcp/node1:7447"]
    for cfg in (k8s_cfg, slurm_cfg):
        assert cfg.replay.storage_dir and cfg.replay.expert_path
