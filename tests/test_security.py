"""The secure profile: ACL generation, credential loading, certificate creation, and a real TLS router.

The last tests open a real Zenoh router on loopback with the config ``asrse3 certs`` writes, and real client
sessions with each user's credentials: what the access-control table forbids must not arrive.
"""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import time
import types
from pathlib import Path

import pytest
import zenoh
from conftest import free_port

from common.config import load_config
from common.ops.certs import certs_main
from common.security import (
    ENV_PASSWORD,
    ENV_PASSWORD_FILE,
    ENV_USER,
    SecurityError,
    access_control,
    apply_client_security,
    credentials,
    for_role,
    grants,
    role_user,
    router_config,
    router_config_json5,
)

RUN = "sec"


def _rules_of(acl: dict, user: str) -> list[dict]:
    (policy,) = [p for p in acl["policies"] if p["subjects"] == [user]]
    return [r for r in acl["rules"] if r["id"] in policy["rules"]]


def _allowed(acl: dict, user: str, message: str, flow: str) -> set[str]:
    return {
        k
        for r in _rules_of(acl, user)
        if message in r["messages"] and flow in r["flows"]
        for k in r["key_exprs"]
    }


def test_acl_is_default_deny_with_the_design_table():
    acl = access_control(RUN, ["0", "7"])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert len({r["id"] for r in acl["rules"]}) == len(acl["rules"])
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert set(subjects) == {"replay", "learner", "operator", "inference", "actor-0", "actor-7"}
    assert subjects["actor-7"] == {
        "id": "actor-7",
        "usernames": ["actor-7"],
        "cert_common_names": ["actor-7"],
    }
    p = f"asrse3/{RUN}"
    assert _allowed(acl, "actor-7", "put", "ingress") == {f"{p}/transitions/7", f"{p}/stats/actor/7"}
    assert _allowed(acl, "actor-7", "liveliness_token", "ingress") == {f"{p}/alive/actor/7"}
    assert _allowed(acl, "actor-7", "declare_queryable", "ingress") == set()
    assert f"{p}/weights" in _allowed(acl, "actor-7", "put", "egress")  # it receives weights
    assert _allowed(acl, "learner", "put", "ingress") == {f"{p}/weights", f"{p}/stats/learner/*"}
    assert _allowed(acl, "replay", "declare_queryable", "ingress") == {f"{p}/sample"}
    assert _allowed(acl, "learner", "query", "ingress") == {f"{p}/sample"}
    assert _allowed(acl, "operator", "put", "ingress") == {f"{p}/control"}
    for user in ("actor-0", "replay", "learner", "inference"):
        assert f"{p}/control" not in _allowed(acl, user, "put", "ingress"), user
        assert f"{p}/control" in _allowed(acl, user, "put", "egress"), user
    for user in ("actor-0", "replay", "operator", "inference"):
        assert f"{p}/weights" not in _allowed(acl, user, "put", "ingress"), user


def test_acl_refuses_unknown_users_and_bad_names():
    with pytest.raises(SecurityError, match="unknown Zenoh user"):
        grants("admin")
    with pytest.raises(ValueError, match="actor id"):
        access_control(RUN, ["a/b"])
    with pytest.raises(SecurityError, match="tls/ only"):
        router_config(Path("/x"), RUN, ["0"], "tcp/0.0.0.0:7447")


def _sec(**kw) -> types.SimpleNamespace:
    return types.SimpleNamespace(enabled=True, dir=kw.get("dir", ""), user=kw.get("user", ""))


def test_credentials_from_dir_env_and_file(tmp_path, monkeypatch):
    for var in (ENV_USER, ENV_PASSWORD, ENV_PASSWORD_FILE):
        monkeypatch.delenv(var, raising=False)
    (tmp_path / "actor-3.password").write_text("s3cret\n")
    assert credentials(_sec(dir=str(tmp_path), user="actor-3")) == ("actor-3", "s3cret")
    with pytest.raises(SecurityError, match="transport.security.user is empty"):
        credentials(_sec(dir=str(tmp_path)))
    monkeypatch.setenv(ENV_USER, "actor-3")
    assert credentials(_sec(dir=str(tmp_path))) == ("actor-3", "s3cret")
    with pytest.raises(SecurityError, match=r"cannot read .*learner.password") as err:
        credentials(_sec(dir=str(tmp_path), user="learner"))
    assert "s3cret" not in str(err.value)
    pw_file = tmp_path / "elsewhere"
    pw_file.write_text("from-file")
    monkeypatch.setenv(ENV_PASSWORD_FILE, str(pw_file))
    assert credentials(_sec(user="learner")) == ("learner", "from-file")
    monkeypatch.setenv(ENV_PASSWORD, "from-env")
    assert credentials(_sec(user="learner")) == ("learner", "from-env")
    monkeypatch.delenv(ENV_PASSWORD)
    pw_file.write_text("  \n")
    with pytest.raises(SecurityError, match="is empty"):
        credentials(_sec(user="learner"))


def test_config_section_and_client_checks(tmp_path):
    cfg = load_config(None, ["transport.security.enabled=true", "transport.security.user=replay"])
    assert cfg.transport.security.enabled and cfg.transport.security.user == "replay"
    with pytest.raises(ValueError, match="transport.security.password"):
        load_config(None, ["transport.security.password=x"])  # no way to pass a password on the command line
    conf = zenoh.Config()
    t = cfg.transport
    with pytest.raises(SecurityError, match="needs transport.mode client"):
        apply_client_security(conf, t)
    t.mode, t.connect = "client", ["tcp/127.0.0.1:7447"]
    with pytest.raises(SecurityError, match="tls/ endpoints only"):
        apply_client_security(conf, t)
    t.connect, t.security.dir = ["tls/localhost:7447"], str(tmp_path)
    (tmp_path / "replay.password").write_text("pw")
    with pytest.raises(SecurityError, match="CA certificate"):
        apply_client_security(conf, t)


@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("secure")
    port = free_port()
    assert (
        certs_main(["--out", str(out), "--actors", "2", "--run", RUN, "--listen", f"tls/127.0.0.1:{port}"])
        == 0
    )
    return out, port


def test_certs_files_permissions_and_chain(secrets_dir):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    out, _ = secrets_dir
    users = ["replay", "learner", "operator", "inference", "actor-0", "actor-1"]
    for name in ["ca", "router", *users]:
        assert stat.S_IMODE((out / f"{name}.key").stat().st_mode) == 0o600, name
    for user in users:
        assert stat.S_IMODE((out / f"{user}.password").stat().st_mode) == 0o600
    assert stat.S_IMODE((out / "users.txt").stat().st_mode) == 0o600
    dictionary = dict(line.split(":", 1) for line in (out / "users.txt").read_text().splitlines())
    assert set(dictionary) == set(users)
    assert dictionary["actor-1"] == (out / "actor-1.password").read_text().strip()
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    for name in ["router", "actor-1"]:
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    conf = json.loads((out / "router.json5").read_text().split("\n", 1)[1])
    assert conf["transport"]["link"]["protocols"] == ["tls"]
    assert conf["access_control"]["default_permission"] == "deny"


def test_router_template_is_generated_and_openssl_recipe_works(tmp_path, monkeypatch):
    from conftest import ROOT

    template = ROOT / "deploy/secure/router.json5"
    want = router_config_json5(Path("SECRETS_DIR"), "*", ["0", "1"], "tls/0.0.0.0:7447")
    assert template.read_text() == want, (
        "deploy/secure/router.json5 is stale: regenerate it (docs/security.md)"
    )
    if shutil.which("openssl") is None:
        pytest.skip("openssl is missing")
    out = tmp_path / "ossl"
    subprocess.run(
        ["bash", str(ROOT / "deploy/secure/make_certs.sh"), str(out), "localhost,127.0.0.1"], check=True
    )
    port = free_port()
    conf = zenoh.Config.from_file(str(out / "router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    router = zenoh.open(conf)
    try:
        _client(out, port, "actor-1").close()
        monkeypatch.setenv(ENV_PASSWORD, "wrong")
        with pytest.raises(zenoh.ZError):
            _client(out, port, "actor-1").close()
    finally:
        router.close()


def test_client_config_has_tls_mtls_credentials_and_no_shared_memory(secrets_dir):
    out, port = secrets_dir
    cfg = load_config(None, ["transport.mode=client", f"transport.connect=[tls/localhost:{port}]"])
    cfg.transport.security.enabled, cfg.transport.security.dir = True, str(out)
    cfg.transport.security.user = "actor-1"
    conf = zenoh.Config()
    apply_client_security(conf, cfg.transport)
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["connect_certificate"] == str(out / "actor-1.pem") and tls["enable_mtls"] is True
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "actor-1"
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


def _client(out: Path, port: int, user: str | None, **over) -> zenoh.Session:
    conf = zenoh.Config()
    endpoint = over.get("endpoint", f"tls/localhost:{port}")
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        sec = _sec(dir=str(out), user=user)
        apply_client_security(conf, types.SimpleNamespace(mode="client", connect=[endpoint], security=sec))
    for key, value in over.get("json5", {}).items():
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


@pytest.fixture(scope="module")
def router(secrets_dir):
    out, port = secrets_dir
    session = zenoh.open(zenoh.Config.from_file(str(out / "router.json5")))
    yield out, port
    session.close()


def test_open_session_in_the_secure_profile(router, caplog):
    import logging

    from common.transport import open_session

    caplog.set_level(logging.DEBUG)
    out, port = router
    over = [
        "transport.mode=client",
        f"transport.connect=[tls/localhost:{port}]",
        "transport.security.enabled=true",
    ]
    cfg = load_config(None, [*over, f"transport.security.dir={out}", "transport.security.user=learner"])
    open_session(cfg.transport).close()
    assert (out / "learner.password").read_text().strip() not in caplog.text
    cfg.transport.security.user = "actor-9"  # no such user: its files are missing
    with pytest.raises(SecurityError, match="actor-9.password"):
        open_session(cfg.transport)


def test_each_role_defaults_to_its_own_user_and_an_explicit_one_wins(monkeypatch):
    monkeypatch.delenv(ENV_USER, raising=False)
    assert [role_user(r, 7) for r in ("actor", "replay", "learner", "inference", "operator")] == [
        "actor-7", "replay", "learner", "inference", "operator",
    ]  # fmt: skip
    with pytest.raises(SecurityError, match="no Zenoh user for role 'router'"):
        role_user("router")
    with pytest.raises(ValueError, match="actor id"):
        role_user("actor", "a/b")
    open_cfg = load_config(None).transport
    assert for_role(open_cfg, "actor", 3) is open_cfg  # the open profile has no users
    cfg = load_config(None, ["transport.security.enabled=true"]).transport
    assert for_role(cfg, "actor", 3).security.user == "actor-3"
    assert for_role(cfg, "learner", 0).security.user == "learner"
    assert cfg.security.user == ""  # a copy: the run config itself is not changed
    monkeypatch.setenv(ENV_USER, "actor-5")  # the environment names the user: it wins over the role's
    monkeypatch.setenv(ENV_PASSWORD, "pw")
    assert credentials(for_role(cfg, "actor", 3).security) == ("actor-5", "pw")
    monkeypatch.delenv(ENV_USER)
    cfg.security.user = "operator"
    assert for_role(cfg, "actor", 3).security.user == "operator"


def test_role_runtimes_connect_as_their_own_user_without_a_user_setting(router, caplog, monkeypatch):
    """Actor 1 and the learner open their sessions with one config that names no user; the router's ACL lets
    each put only its own stats, so the operator seeing both proves each authenticated as its role's user."""
    import logging

    from common.runtime import RoleRuntime
    from common.wire import decode_stats

    caplog.set_level(logging.DEBUG)
    monkeypatch.delenv(ENV_USER, raising=False)
    out, port = router
    cfg = load_config(None, [
        f"run.name={RUN}", "transport.mode=client", f"transport.connect=[tls/localhost:{port}]",
        "transport.security.enabled=true", f"transport.security.dir={out}",
    ])  # fmt: skip
    seen: list[tuple[str, str]] = []
    operator = _client(out, port, "operator")
    operator.declare_subscriber(
        f"asrse3/{RUN}/stats/**",
        lambda x: seen.append((lambda st: (st.role, st.ident))(decode_stats(x.payload.to_bytes()))),
    )
    runtimes = [RoleRuntime(cfg, "actor", 1), RoleRuntime(cfg, "learner", 0)]
    try:
        deadline = time.monotonic() + 10
        while not {("actor", "1"), ("learner", "0")} <= set(seen) and time.monotonic() < deadline:
            for rt in runtimes:
                rt.publish_stats({"n": 1})
            time.sleep(0.2)
    finally:
        for rt in runtimes:
            rt.close()
        operator.close()
    assert {("actor", "1"), ("learner", "0")} <= set(seen)
    for user in ("actor-1", "learner"):
        assert (out / f"{user}.password").read_text().strip() not in caplog.text
    with pytest.raises(SecurityError, match="actor-9.password"):  # actor 9 has no credentials
        RoleRuntime(cfg, "actor", 9)


def test_refused_at_open_without_valid_credentials(router, monkeypatch):
    out, port = router
    ca = str(out / "ca.pem")
    tls = {"root_ca_certificate": ca, "connect_certificate": str(out / "actor-0.pem")}
    tls |= {"connect_private_key": str(out / "actor-0.key"), "enable_mtls": True}
    cases = {
        "no credentials at all": {"json5": {"transport/link/tls": {"root_ca_certificate": ca}}},
        "certificate but no password": {"json5": {"transport/link/tls": tls}},
        "plain tcp to the TLS port": {"endpoint": f"tcp/127.0.0.1:{port}"},
    }
    for what, over in cases.items():
        with pytest.raises(zenoh.ZError):
            _client(out, port, None, **over).close()
            pytest.fail(f"{what}: the router accepted the session")
    monkeypatch.setenv(ENV_PASSWORD, "wrong-password")
    with pytest.raises(zenoh.ZError):
        _client(out, port, "actor-0").close()


def test_acl_stops_what_the_table_forbids(router):
    out, port = router
    p = f"asrse3/{RUN}"
    s = {u: _client(out, port, u) for u in ("learner", "replay", "operator", "actor-0", "actor-1")}
    got: dict[str, list] = {k: [] for k in ("a0_weights", "a0_control", "replay_transitions", "op_stats")}
    try:
        s["actor-0"].declare_subscriber(
            f"{p}/weights", lambda x: got["a0_weights"].append(x.payload.to_bytes())
        )
        s["actor-0"].declare_subscriber(
            f"{p}/control", lambda x: got["a0_control"].append(x.payload.to_bytes())
        )
        s["replay"].declare_subscriber(
            f"{p}/transitions/*", lambda x: got["replay_transitions"].append(str(x.key_expr))
        )
        s["operator"].declare_subscriber(f"{p}/stats/**", lambda x: got["op_stats"].append(str(x.key_expr)))
        s["replay"].declare_queryable(f"{p}/sample", lambda q: (q.reply(q.key_expr, b"real batch"), q.drop()))
        s["actor-1"].declare_queryable(f"{p}/sample", lambda q: (q.reply(q.key_expr, b"FAKE"), q.drop()))
        s["actor-1"].declare_queryable(
            f"{p}/weights/latest", lambda q: (q.reply(q.key_expr, b"FAKE"), q.drop())
        )
        s["learner"].declare_queryable(
            f"{p}/weights/latest", lambda q: (q.reply(q.key_expr, b"w1"), q.drop())
        )
        time.sleep(1.0)
        s["learner"].put(f"{p}/weights", b"real weights")
        s["actor-1"].put(f"{p}/weights", b"poison")
        s["actor-0"].put(f"{p}/transitions/0", b"own")
        s["actor-0"].put(f"{p}/transitions/1", b"impersonated")
        s["actor-0"].put(f"{p}/stats/actor/0", b"own stats")
        s["actor-0"].put(f"{p}/stats/learner/0", b"fake learner stats")
        for sender in ("actor-1", "replay", "learner"):
            s[sender].put(f"{p}/control", b"stop")
        s["operator"].put(f"{p}/control", b"operator stop")
        time.sleep(1.0)

        def answers(user: str, key: str) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in s[user].get(key, timeout=2.0) if r.ok is not None]

        assert answers("learner", f"{p}/sample") == [b"real batch"]
        assert answers("actor-0", f"{p}/sample") == []
        assert answers("actor-0", f"{p}/weights/latest") == [b"w1"]
        assert got["a0_weights"] == [b"real weights"]
        assert got["a0_control"] == [b"operator stop"]
        assert got["replay_transitions"] == [f"{p}/transitions/0"]
        assert got["op_stats"] == [f"{p}/stats/actor/0"]
        tokens = [s["actor-0"].liveliness().declare_token(f"{p}/alive/actor/{k}") for k in ("0", "1")]
        tokens.append(s["actor-0"].liveliness().declare_token(f"{p}/alive/learner/0"))
        time.sleep(0.5)
        alive = [
            str(r.ok.key_expr) for r in s["operator"].liveliness().get(f"{p}/alive/**", timeout=2.0) if r.ok
        ]
        assert alive == [f"{p}/alive/actor/0"]
    finally:
        for session in s.values():
            session.close()


def test_remote_actors_find_and_query_inference_servers_and_nothing_else(router):
    """Central inference in the secure profile: an actor sees the inference servers' liveliness tokens (the
    ``actor.remote.ServerSet`` it picks a server from) and its ``act`` query is answered by the ``inference``
    user; another actor cannot answer ``act`` nor pose as a server, and the inference user cannot publish
    weights."""
    from actor.remote import ServerSet
    from common.keys import Keys

    out, port = router
    p = f"asrse3/{RUN}"
    s = {u: _client(out, port, u) for u in ("inference", "actor-0", "actor-1")}
    got: list[bytes] = []
    try:
        s["inference"].declare_queryable(f"{p}/act/0", lambda q: (q.reply(q.key_expr, b"action"), q.drop()))
        s["actor-1"].declare_queryable(f"{p}/act/evil", lambda q: (q.reply(q.key_expr, b"FAKE"), q.drop()))
        s["actor-0"].declare_subscriber(f"{p}/weights", lambda x: got.append(x.payload.to_bytes()))
        tokens = [s["inference"].liveliness().declare_token(f"{p}/alive/inference/0")]
        tokens.append(s["actor-1"].liveliness().declare_token(f"{p}/alive/inference/evil"))
        servers = ServerSet(s["actor-0"], Keys(RUN))
        time.sleep(1.0)
        s["inference"].put(f"{p}/weights", b"poison")
        time.sleep(0.5)

        def answers(key: str) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in s["actor-0"].get(key, timeout=2.0) if r.ok is not None]

        assert servers.alive == ["0"]
        assert answers(f"{p}/act/0") == [b"action"]
        assert answers(f"{p}/act/evil") == []
        assert got == []
        servers.close()
    finally:
        for session in s.values():
            session.close()
