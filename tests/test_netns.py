"""Several hosts: the secure profile across network namespaces joined by veth links (docs/security.md).

Hosts: ``router`` (the Zenoh router, TLS only, with the access-control policy), ``learn`` (replay +
learner), ``act0`` and ``act1`` (one actor each); the test process itself is the operator's host. One bridge
in the router namespace links them. A short real training run (tiny 2s config) then checks that

- training works across hosts: actors play episodes and load advancing weight versions;
- a client with no password, a wrong password, no client certificate, or plain TCP is refused at open;
- an actor's credential cannot publish weights (a version 2^40 copy of the real weights), control
  (``stop``) or answer ``sample``: the learner and actors keep their versions and the run goes on;
- the traffic is TLS: every connection to the router starts with a TLS handshake record and no
  key expression of the run appears in clear on the wire (raw packet capture on the router's bridge);
- no password appears in any role's log.

Needs root and iproute2 (``ip netns``); CI (``CI=true``) fails instead of skipping when they are missing.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
import yaml
import zenoh
from conftest import ROOT

from common.security import ENV_PASSWORD, apply_client_security
from common.wire import decode_stats, encode_control

pytestmark = pytest.mark.slow

RUN = "netns"
SUBNET = "10.213.77"
ROUTER_IP = f"{SUBNET}.1"
OPERATOR_IP = f"{SUBNET}.9"
PORT = 7447
HOSTS = {"learn": 2, "act0": 3, "act1": 4}  # namespace -> last octet; the router namespace holds the bridge
CAPTURE = r"""
import json, signal, socket, struct, sys, time
out, port, deadline = sys.argv[1], int(sys.argv[2]), time.monotonic() + float(sys.argv[3])
s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(3))  # ETH_P_ALL: outgoing packets too
s.settimeout(0.5)  # unbound: every interface of the namespace (bridge ports and bridge)
flows, clear, packets = {}, 0, 0
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
try:
    while time.monotonic() < deadline:
        try:
            pkt = s.recv(65535)
        except socket.timeout:
            continue
        ip = pkt[14:]
        if pkt[12:14] != b"\x08\x00" or ip[9] != 6:
            continue
        tcp = ip[(ip[0] & 15) * 4:]
        sport, dport = struct.unpack("!HH", tcp[:4])
        if port not in (sport, dport):
            continue
        payload = tcp[(tcp[12] >> 4) * 4:]
        if not payload:
            continue
        packets += 1
        clear += payload.count(b"asrse3/")
        key = "%s:%d>%s:%d" % (socket.inet_ntoa(ip[12:16]), sport, socket.inet_ntoa(ip[16:20]), dport)
        flows[key] = (flows.get(key, "") + payload[:16].hex())[:32]
finally:
    json.dump({"flows": flows, "clear": clear, "packets": packets}, open(out, "w"))
"""


def _sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=30)


class Hosts:
    """Network namespaces (router + ``HOSTS``) on one bridge, plus a veth to the test's own namespace."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.ns = {name: f"a3{tag}{name}" for name in ["router", *HOSTS]}
        self.link = f"a3op{tag}"

    def __enter__(self) -> Hosts:
        r = self.ns["router"]
        try:
            _sh("ip", "netns", "add", r)
            _sh("ip", "-n", r, "link", "set", "lo", "up")
            _sh("ip", "-n", r, "link", "add", "br0", "type", "bridge")
            _sh("ip", "-n", r, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
            _sh("ip", "-n", r, "link", "set", "br0", "up")
            for name, octet in HOSTS.items():
                ns = self.ns[name]
                _sh("ip", "netns", "add", ns)
                _sh("ip", "-n", ns, "link", "set", "lo", "up")
                self._veth(f"b{octet}", ns, "eth0", f"{SUBNET}.{octet}")
            self._veth("b9", None, self.link, OPERATOR_IP)
        except BaseException:
            self.__exit__()
            raise
        return self

    def _veth(self, bridge_end: str, ns: str | None, name: str, address: str) -> None:
        r = self.ns["router"]
        where = ["netns", ns] if ns else []
        _sh("ip", "link", "add", name, *where, "type", "veth", "peer", "name", bridge_end, "netns", r)
        _sh("ip", "-n", r, "link", "set", bridge_end, "master", "br0", "up")
        prefix = ["ip", "-n", ns] if ns else ["ip"]
        _sh(*prefix, "addr", "add", f"{address}/24", "dev", name)
        _sh(*prefix, "link", "set", name, "up")

    def __exit__(self, *exc: object) -> None:
        for ns in self.ns.values():  # deleting a namespace deletes its veth ends and their peers
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
        subprocess.run(["ip", "link", "del", self.link], capture_output=True, timeout=30)

    def popen(self, host: str, args: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
        cmd = ["ip", "netns", "exec", self.ns[host], *args]
        with open(log, "wb") as f:
            return subprocess.Popen(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env=env)


def _prerequisites() -> str | None:
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if shutil.which("ip") is None:
        return "needs iproute2 (apt-get install iproute2)"
    return None


def _write_config(tmp: Path, secrets: Path) -> Path:
    cfg = yaml.safe_load((ROOT / "deploy/configs/default.yaml").read_text())
    cfg["run"] = {"name": RUN, "out_dir": str(tmp / "runs")}
    cfg["model"]["width"] = 0.125
    cfg["learner"] |= {"device": "cpu", "pretrain_steps": 6, "weights_every": 2, "target_update": 4}
    cfg["learner"] |= {"batch_size": 8, "checkpoint_seconds": 600}
    cfg["replay"] = {"min_size": 8}
    cfg["transport"] = {
        "mode": "client",
        "connect": [f"tls/{ROUTER_IP}:{PORT}"],
        "security": {"enabled": True, "dir": str(secrets)},
    }
    path = tmp / "secure.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _session(
    secrets: Path, user: str | None, endpoint: str = f"tls/{ROUTER_IP}:{PORT}", **json5
) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        sec = type("S", (), {"enabled": True, "dir": str(secrets), "user": user})()
        apply_client_security(
            conf, type("T", (), {"mode": "client", "connect": [endpoint], "security": sec})()
        )
    for key, value in json5.items():
        conf.insert_json5(key.replace("__", "/"), json.dumps(value))
    return zenoh.open(conf)


class Picture:
    """The operator's view (``stats/**``): the newest stats of every role and how many messages each sent
    (an actor sends one per finished episode)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.latest: dict[str, dict] = {}
        self.count: dict[str, int] = {}
        self._sub = session.declare_subscriber(f"asrse3/{RUN}/stats/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        stats = decode_stats(sample.payload.to_bytes())
        who = f"{stats.role}/{stats.ident}"
        self.latest[who] = dict(stats.data)
        self.count[who] = self.count.get(who, 0) + 1

    def get(self, who: str, field: str, default: float = 0) -> float:
        return self.latest.get(who, {}).get(field, default)

    def episodes(self) -> int:
        return sum(n for who, n in self.count.items() if who.startswith("actor/"))

    def wait(self, what: str, cond, timeout: float) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}; stats: {json.dumps(self.latest)[:2000]}")
            time.sleep(0.5)


def _wait_for_router(secrets: Path, router: subprocess.Popen, timeout: float = 30.0) -> zenoh.Session:
    """The operator's session, once the router accepts it."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return _session(secrets, "operator")
        except zenoh.ZError:
            if router.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _assert_refused(secrets: Path, monkeypatch) -> None:
    """No password, wrong password, no client certificate, plain TCP: refused at open."""
    ca = str(secrets / "ca.pem")
    cert = {
        "connect_certificate": str(secrets / "actor-0.pem"),
        "connect_private_key": str(secrets / "actor-0.key"),
    }
    cases = {
        "no credentials": {"transport__link__tls": {"root_ca_certificate": ca}},
        "certificate, no password": {
            "transport__link__tls": {"root_ca_certificate": ca, "enable_mtls": True, **cert}
        },
        "password, no certificate": {
            "transport__link__tls": {"root_ca_certificate": ca},
            "transport__auth__usrpwd": {
                "user": "actor-0",
                "password": (secrets / "actor-0.password").read_text().strip(),
            },
        },
    }
    for what, over in cases.items():
        with pytest.raises(zenoh.ZError):
            _session(secrets, None, **over).close()
            pytest.fail(f"{what}: the router accepted the session")
    with pytest.raises(zenoh.ZError):
        _session(secrets, None, endpoint=f"tcp/{ROUTER_IP}:{PORT}").close()
    monkeypatch.setenv(ENV_PASSWORD, "wrong")
    with pytest.raises(zenoh.ZError):
        _session(secrets, "actor-0").close()
    monkeypatch.delenv(ENV_PASSWORD)


def _attack_with_actor_credentials(secrets: Path) -> dict[str, int]:
    """As actor-0: poison weights (version 2^40), stop the run, answer ``sample``. Returns what got through."""
    p = f"asrse3/{RUN}"
    session = _session(secrets, "actor-0")
    reached = {"sample_queries": 0}

    def fake_sample(query: zenoh.Query) -> None:
        reached["sample_queries"] += 1
        query.reply(query.key_expr, b"\x80")
        query.drop()

    queryable = session.declare_queryable(f"{p}/sample", fake_sample)
    try:
        replies = [r.ok.payload.to_bytes() for r in session.get(f"{p}/weights/latest", timeout=10) if r.ok]
        assert replies, "actor-0 may query weights/latest but got no answer"
        msg = msgpack.unpackb(replies[0], raw=False)
        msg["version"] = 2**40
        poison = msgpack.packb(msg, use_bin_type=True)
        for _ in range(5):
            session.put(f"{p}/weights", poison)
            session.put(f"{p}/control", encode_control("stop"))
            time.sleep(1.0)
        time.sleep(3.0)
    finally:
        queryable.undeclare()
        session.close()
    return reached


def _tls_capture(hosts: Hosts, out: Path, seconds: float) -> subprocess.Popen:
    cmd = [sys.executable, "-c", CAPTURE, str(out), str(PORT), str(seconds)]
    return hosts.popen("router", cmd, out.with_suffix(".log"))


def _make_secrets(tmp_path: Path) -> Path:
    secrets = tmp_path / "secrets"
    subprocess.run(
        [sys.executable, "-m", "common.cli", "certs", "--out", str(secrets), "--actors", "2", "--run", RUN,
         "--router-host", ROUTER_IP, "--listen", f"tls/{ROUTER_IP}:{PORT}"],
        check=True, cwd=ROOT, capture_output=True, timeout=60,
    )  # fmt: skip
    return secrets


def _start_roles(hosts: Hosts, tmp_path: Path, secrets: Path, expert: Path, procs: list) -> zenoh.Session:
    """Router on ``router``, replay + learner on ``learn``, actor i on ``act<i>``; the operator's session."""
    config = _write_config(tmp_path, secrets)
    py = [sys.executable, "-m", "common.cli"]

    def role(user: str, *args: str) -> list[str]:
        return [*py, *args, "--config", str(config), "--set", f"transport.security.user={user}"]

    router = [*py, "router", "--zenoh-config", str(secrets / "router.json5")]
    procs.append(hosts.popen("router", router, tmp_path / "router.log"))
    operator = _wait_for_router(secrets, procs[-1])
    procs.append(
        hosts.popen(
            "learn",
            role("replay", "replay", "--expert", str(expert), "--run-dir", str(tmp_path / "runs" / RUN)),
            tmp_path / "replay.log",
        )
    )
    learner = role("learner", "learner", "--run-dir", str(tmp_path / "runs" / RUN))
    procs.append(hosts.popen("learn", learner, tmp_path / "learner.log"))
    for i in (0, 1):
        actor = role(f"actor-{i}", "actor", "--id", str(i), "--incarnation", "0")
        procs.append(hosts.popen(f"act{i}", actor, tmp_path / f"actor{i}.log"))
    return operator


def _check_training_survives_the_attack(picture: Picture, secrets: Path) -> None:
    """Actors play on advancing weights; actor-0's credential changes nothing; training goes on."""

    def actor_versions() -> list[float]:
        return [picture.get(f"actor/{i}", "policy_version") for i in (0, 1)]

    ready = lambda: min(actor_versions()) >= 2 and picture.episodes() >= 2  # noqa: E731
    picture.wait("actors playing on learned weights", ready, 100)
    before = {"learner": picture.get("learner/0", "version"), "episodes": picture.episodes()}
    reached = _attack_with_actor_credentials(secrets)
    assert reached["sample_queries"] == 0, "the learner's sample queries reached actor-0's fake queryable"
    learner_version = picture.get("learner/0", "version")
    assert before["learner"] <= learner_version < 10**6, "the learner's version was disturbed"
    assert max(actor_versions()) < 10**6, f"an actor loaded the poisoned weights: {actor_versions()}"
    picture.wait("training going on after the attack", lambda: picture.episodes() > before["episodes"], 60)
    picture.wait("the actors loading newer weights", lambda: min(actor_versions()) > learner_version, 60)


def _check_capture(path: Path) -> None:
    """TLS on every role's connection, no key expression in clear; only the plain-TCP probe is not TLS."""
    seen = json.loads(path.read_text())
    assert seen["packets"] > 100 and len(seen["flows"]) >= 8, seen
    assert seen["clear"] == 0, "a key expression of the run appeared in clear on the wire"
    to_router = {k.split(">")[0]: v for k, v in seen["flows"].items() if k.endswith(f">{ROUTER_IP}:{PORT}")}
    roles = {k: v for k, v in to_router.items() if not k.startswith(f"{OPERATOR_IP}:")}
    assert len(roles) >= 4 and all(v.startswith("1603") for v in roles.values()), roles  # TLS handshake
    not_tls = [k for k, v in to_router.items() if not v.startswith("1603")]
    # A refused plain-TCP open may be retried by Zenoh, so the probe can show as one or more connections.
    assert not_tls and all(k.startswith(f"{OPERATOR_IP}:") for k in not_tls), (
        f"only the test's plain-TCP probe (from {OPERATOR_IP}) may be without TLS: {not_tls}"
    )


def test_secure_training_across_hosts(tmp_path, expert_file, monkeypatch):
    missing = _prerequisites()
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"several-hosts test cannot run in CI: {missing}")
        pytest.skip(missing)
    secrets = _make_secrets(tmp_path)
    procs: list[subprocess.Popen] = []
    with Hosts() as hosts:
        try:
            procs.append(_tls_capture(hosts, tmp_path / "capture.json", 60))
            time.sleep(0.5)
            operator = _start_roles(hosts, tmp_path, secrets, expert_file, procs)
            _assert_refused(secrets, monkeypatch)
            _check_training_survives_the_attack(Picture(operator), secrets)
            assert all(p.poll() is None for p in procs[1:]), "a role exited during the run"
            operator.close()
        finally:
            for p in reversed(procs):
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
    _check_capture(tmp_path / "capture.json")
    passwords = [f.read_text().strip() for f in secrets.glob("*.password")]
    for log in tmp_path.glob("*.log"):
        text = log.read_text(errors="replace")
        assert not any(pw in text for pw in passwords), f"a password appears in {log.name}"
