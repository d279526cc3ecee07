"""deploy/k8s: the overlays render with `kubectl kustomize`, validate against the Kubernetes schemas, and start
the same role commands, flags and run config keys as the Slurm batch script (deploy/slurm) — the gpu overlay
with its inference servers and remote actors as `asrse3.sbatch --inference N`, the secure overlay as
`asrse3.sbatch --inference N --secure DIR`."""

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
from common.ops.certs import certs_main
from common.rundir import RunDir

K8S = ROOT / "deploy" / "k8s"
SLURM = ROOT / "deploy" / "slurm"
ROLES = ("router", "replay", "learner", "inference", "actor")
OVERLAYS = ("cpu", "gpu", "secure")
CREDENTIALS = "/etc/asrse3/credentials"
# What each overlay runs: inference servers (and remote actors), the secure profile.
INFERENCE = {"cpu": False, "gpu": True, "secure": True}
SECURE = {"cpu": False, "gpu": False, "secure": True}
SECURE_ACTORS = [("StatefulSet", "asrse3-actor-0"), ("StatefulSet", "asrse3-actor-1")]  # one per actor id
# Keys a launcher sets in the run config; every other key is the run's own (deploy/configs/default.yaml).
DEPLOY_KEYS = {
    "transport.mode",
    "transport.connect",
    "transport.listen",
    "transport.shared_memory",
    "replay.storage_dir",
    "replay.expert_path",
}
# Keys an overlay sets beyond those, and the same keys asrse3.sbatch sets for --inference / --secure.
OVERLAY_KEYS = {"actor.inference", "transport.security.enabled", "transport.security.dir"}
# Slurm actors and inference servers keep summaries (and actors incarnation records) in the shared run
# folder; pods have none.
ALLOWED_FLAG_DIFFERENCES = {"actor": {"--run-dir"}, "inference": {"--run-dir"}}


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


@pytest.fixture(scope="module", params=OVERLAYS)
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


def _actor_pods(docs: list[dict]) -> dict[str, dict]:
    return {name: spec for name, spec in _pods(docs).items() if name.startswith("asrse3-actor")}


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


def _slurm_commands(tmp_path: Path, secure: Path | None) -> dict[str, list[str]]:
    """What deploy/slurm/role.sh runs for each role (with a stand-in asrse3 that records its argv)."""
    home, run = tmp_path / "home", tmp_path / "run"
    (home / ".venv" / "bin").mkdir(parents=True)
    fake = home / ".venv" / "bin" / "asrse3"
    fake.write_text('#!/bin/sh\nprintf "%s\\n" "$@" > "$ASRSE3_RUN_DIR/argv"\n')
    fake.chmod(0o755)
    RunDir(run).create().checkpoint.write_bytes(b"")  # so that the learner's --resume shows
    env = dict(
        os.environ, ASRSE3_HOME=str(home), ASRSE3_RUN_DIR=str(run), ASRSE3_ROUTER_ENDPOINT="tcp/node1:7447",
        SLURM_PROCID="1", SLURM_STEP_ID="3", SLURM_JOB_ID="9",
    )  # fmt: skip
    env.pop("ASRSE3_ZENOH_USER", None)
    if secure is not None:
        env |= {"ASRSE3_SECURE_DIR": str(secure), "ASRSE3_ROUTER_ENDPOINT": "tls/node1:7447"}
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
    workloads = {
        (d["kind"], d["metadata"]["name"]) for d in docs if d["kind"] in ("Deployment", "StatefulSet")
    }
    want = {
        ("Deployment", "asrse3-router"),
        ("StatefulSet", "asrse3-replay"),
        ("Deployment", "asrse3-learner"),
    }
    want |= (
        set(SECURE_ACTORS) if SECURE[overlay] else {("Deployment", "asrse3-actor")}
    )  # one per id when secure
    if INFERENCE[overlay]:
        want.add(("StatefulSet", "asrse3-inference"))
    assert workloads == want
    services = {"asrse3-router", "asrse3-replay"} | ({"asrse3-inference"} if INFERENCE[overlay] else set())
    assert set(_by_kind(docs, "Service")) == services | ({"asrse3-actor"} if SECURE[overlay] else set())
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
    gpu = 1 if overlay != "cpu" else None
    assert gpus == {
        "asrse3-router": None,
        "asrse3-replay": None,
        "asrse3-learner": gpu,
    } | ({"asrse3-inference": gpu} if INFERENCE[overlay] else {}) | {name: None for name in _actor_pods(docs)}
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
        assert vol["secret"].get("optional", False) is not SECURE[overlay], "required in the secure overlay"
        env = [e["name"] for c in spec["containers"] for e in c.get("env", [])]
        assert "ASRSE3_ZENOH_USER" not in env, "each role picks its own user (common.security.role_user)"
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


def _slurm_config(tmp_path: Path, overlay: str, secrets: Path | None) -> Config:
    """The run config asrse3.sbatch writes for the Slurm counterpart of ``overlay``."""
    scheme = "tls" if secrets else "tcp"
    argv = [sys.executable, str(SLURM / "prepare_run.py"), "--run-dir", str(tmp_path / "run2"),
            "--router", f"{scheme}/node1:7447", "--config", str(ROOT / "deploy" / "configs" / "default.yaml"),
            "--inference", "1" if INFERENCE[overlay] else "0"]  # fmt: skip
    if secrets:
        argv += ["--secure", str(secrets), "--actors", "2"]
    made = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    return load_config(RunDir(tmp_path / "run2").config)


def _secrets(tmp_path: Path) -> Path:
    """``asrse3 certs`` output as the Kubernetes Secrets hold it: router.json5 names files in the mount."""
    out = tmp_path / "secrets"
    assert certs_main(["--out", str(out), "--actors", "2", "--router-host", "asrse3-router",
                       "--config-dir", CREDENTIALS]) == 0  # fmt: skip
    return out


def test_same_role_commands_flags_and_config_keys_as_the_slurm_script(rendered, tmp_path):
    overlay, docs = rendered
    secrets = _secrets(tmp_path) if SECURE[overlay] else None
    k8s = _k8s_commands(docs)
    slurm = _slurm_commands(tmp_path, secrets)
    roles = {r for r in ROLES if r != "inference" or INFERENCE[overlay]}
    assert set(k8s) == roles
    for role in roles:
        assert _flags(k8s[role]) ^ _flags(slurm[role]) == ALLOWED_FLAG_DIFFERENCES.get(role, set()), role
    assert k8s["actor"][k8s["actor"].index("--incarnation") + 1] == "auto"
    assert slurm["actor"][slurm["actor"].index("--incarnation") + 1] == "auto"
    assert slurm["actor"][slurm["actor"].index("--id") + 1] == "1", "the Slurm task rank"
    ordinal = "${HOSTNAME##*-}"  # a StatefulSet pod's ordinal
    assert k8s["actor"][k8s["actor"].index("--id") + 1] == ("1" if SECURE[overlay] else "auto")  # its own id
    if INFERENCE[overlay]:
        assert k8s["inference"][k8s["inference"].index("--id") + 1] == ordinal
        assert slurm["inference"][slurm["inference"].index("--id") + 1] == "1", "the Slurm task rank"
    # one run config: the launchers change only the keys they own, and both make every role a router client
    k8s_cfg, slurm_cfg = _config(docs), _slurm_config(tmp_path, overlay, secrets)
    owned = DEPLOY_KEYS | OVERLAY_KEYS
    assert _differing(k8s_cfg) <= owned and _differing(slurm_cfg) <= owned
    assert k8s_cfg.transport.mode == slurm_cfg.transport.mode == "client"
    assert (
        k8s_cfg.actor.inference == slurm_cfg.actor.inference == ("remote" if INFERENCE[overlay] else "local")
    )
    k8s_sec, slurm_sec = k8s_cfg.transport.security, slurm_cfg.transport.security
    assert k8s_sec.enabled == slurm_sec.enabled == SECURE[overlay]
    assert k8s_sec.user == slurm_sec.user == "", "no per-process user: each role picks its own"
    scheme = "tls" if SECURE[overlay] else "tcp"
    service = _by_kind(docs, "Service")["asrse3-router"]
    assert k8s_cfg.transport.connect == [f"{scheme}/asrse3-router:{service['spec']['ports'][0]['port']}"]
    assert slurm_cfg.transport.connect == [f"{scheme}/node1:7447"]
    for cfg in (k8s_cfg, slurm_cfg):
        assert cfg.replay.storage_dir and cfg.replay.expert_path
    if not SECURE[overlay]:
        assert k8s["router"][-1].endswith(":7447") and slurm["router"][-1] == "tcp/node1:7447"
        return
    # secure: the router runs router.json5 from the credentials; every role reads its files from security.dir
    assert k8s["router"][1:] == ["router", "--zenoh-config", f"{k8s_sec.dir}/router.json5"]
    assert slurm["router"][1:] == ["router", "--zenoh-config", f"{slurm_sec.dir}/router.json5"]
    assert k8s_sec.dir == CREDENTIALS and slurm_sec.dir == str(secrets)
    router_json = (secrets / "router.json5").read_text()
    assert f'"{CREDENTIALS}/users.txt"' in router_json and str(secrets) not in router_json


def test_the_slurm_secure_path_refuses_incomplete_credentials(tmp_path):
    """asrse3.sbatch --secure checks the folder before any role starts: each user's files and the port."""
    secrets = tmp_path / "secrets"
    assert certs_main(["--out", str(secrets), "--actors", "1", "--listen", "tls/0.0.0.0:7447"]) == 0

    def prepare(*extra: str) -> subprocess.CompletedProcess:
        argv = [sys.executable, str(SLURM / "prepare_run.py"), "--run-dir", str(tmp_path / "run"),
                "--config", str(ROOT / "deploy" / "configs" / "default.yaml"), *extra]  # fmt: skip
        return subprocess.run(argv, capture_output=True, text=True, timeout=60)

    made = prepare("--router", "tls/n:7447", "--secure", str(secrets), "--actors", "2", "--inference", "1")
    assert made.returncode == 2 and "actor-1.pem" in made.stderr and "asrse3 certs" in made.stderr
    made = prepare("--router", "tls/n:7448", "--secure", str(secrets), "--actors", "1")
    assert made.returncode == 2 and "not port 7448" in made.stderr
    made = prepare("--router", "tcp/n:7447", "--secure", str(secrets), "--actors", "1")
    assert made.returncode == 2 and "tls/ router" in made.stderr
    made = prepare("--router", "tcp/n:7447", "--set", "actor.inference=remote")
    assert made.returncode == 2 and "--inference N" in made.stderr
    assert prepare("--router", "tls/n:7447", "--secure", str(secrets), "--actors", "1").returncode == 0
    made = prepare("--router", "tcp/n:7447")  # resubmitted without --secure: the run is a secure one
    assert made.returncode == 2 and f"--secure {secrets}" in made.stderr


def test_each_secure_actor_pod_mounts_only_its_own_credential():
    """One actor credential is worth one actor (issue 23): no pod of the secure overlay holds another id's."""
    docs = _render("secure")
    pods = _actor_pods(docs)
    assert set(pods) == {name for _, name in SECURE_ACTORS}
    for name, spec in pods.items():
        ident = name.removeprefix("asrse3-actor-")
        (container,) = spec["containers"]
        argv = _argv(container)
        assert argv[argv.index("--id") + 1] == ident, argv
        secrets = [v["secret"]["secretName"] for v in spec["volumes"] if "secret" in v]
        assert secrets == [f"asrse3-credentials-actor-{ident}"], secrets
        assert _by_kind(docs, "StatefulSet")[name]["spec"]["replicas"] == 1, "one process per id"
