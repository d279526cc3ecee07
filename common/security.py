"""The secure profile (docs/security.md): TLS-only links, one Zenoh user per role, a default-deny router ACL.

- ``grants(role)`` is the table of docs/design.md §11 (who may put, subscribe/query, answer which keys);
  ``access_control(run, actor_ids)`` turns it into Zenoh 1.10 ``access_control`` rules, one subject per
  user, matched by user name *and* certificate common name; ``router_config`` is the router's whole config.
- ``apply_client_security(conf, security_cfg)`` adds the client half to a role's ``zenoh.Config``: the CA
  that signed the router, this user's certificate and key (mutual TLS), and the user/password.

Credentials never come from the command line and are never logged: the user name comes from
``transport.security.user``, else ``ASRSE3_ZENOH_USER``, else the role's own user (``for_role``: replay,
learner, inference, ``actor-<id>``, operator); the password from ``ASRSE3_ZENOH_PASSWORD``, the file named
by ``ASRSE3_ZENOH_PASSWORD_FILE``, or ``<security.dir>/<user>.password``.

Actors have one user each (``actor-<id>``) and may only put their own ``transitions/<id>``,
``stats/actor/<id>`` and ``alive/actor/<id>``: that is what stops one actor impersonating another.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.errors import Asrse3Error
from common.keys import check_chunk

ROLE_USERS = ("replay", "learner", "operator", "inference")
ENV_USER = "ASRSE3_ZENOH_USER"
ENV_PASSWORD = "ASRSE3_ZENOH_PASSWORD"
ENV_PASSWORD_FILE = "ASRSE3_ZENOH_PASSWORD_FILE"
MAX_PASSWORD_BYTES = 4096

# Declarations (who subscribes or answers where, who is alive) flow to every user: they carry key names
# only, and a publisher needs to see its subscribers (matching status) before its first put.
_DECLARATIONS = ["declare_subscriber", "declare_queryable", "liveliness_token"]


class SecurityError(Asrse3Error):
    """The secure profile is misconfigured (missing file, credential or user); the message says what to do."""


def actor_user(ident: str | int) -> str:
    """The Zenoh user name of actor ``ident``."""
    return f"actor-{check_chunk(str(ident), 'actor id')}"


def role_user(role: str, ident: str | int = 0) -> str:
    """The user a role process runs as by default: ``actor-<ident>`` for an actor, the role's own name for
    replay, learner and inference, ``operator`` for the operator's tools (status, metrics)."""
    if role == "actor":
        return actor_user(ident)
    if role not in ROLE_USERS:
        raise SecurityError(f"no Zenoh user for role {role!r}: one of actor, {', '.join(ROLE_USERS)}")
    return role


def for_role(transport_cfg: Any, role: str, ident: str | int = 0) -> Any:
    """``transport_cfg`` with ``security.user`` set to ``role_user(role, ident)`` when the secure profile is on
    and neither the config nor ``ASRSE3_ZENOH_USER`` names a user (those still win); otherwise unchanged.
    So a launcher starts every role with one run config and no per-process user setting."""
    sec = transport_cfg.security
    if not sec.enabled or sec.user or os.environ.get(ENV_USER):
        return transport_cfg
    own = dataclasses.replace(sec, user=role_user(role, ident))
    return dataclasses.replace(transport_cfg, security=own)


@dataclass
class Grants:
    """Key expressions (relative to ``asrse3/<run>/``) one user may use, by kind of use."""

    put: list[str] = field(default_factory=list)  # publish
    sub: list[str] = field(default_factory=list)  # subscribe
    query: list[str] = field(default_factory=list)  # send queries (get)
    answer: list[str] = field(default_factory=list)  # declare a queryable and reply
    token: list[str] = field(default_factory=list)  # declare a liveliness token
    watch: list[str] = field(default_factory=list)  # liveliness subscribers and queries


def grants(user: str) -> Grants:
    """What ``user`` may do (docs/design.md §11); a ``SecurityError`` for an unknown user."""
    if user.startswith("actor-"):
        ident = check_chunk(user[len("actor-") :], "actor id")
        return Grants(
            put=[f"transitions/{ident}", f"stats/actor/{ident}"],
            # stats/replay/*: the run's episode count, which the ε schedule follows (actor.schedule)
            sub=[f"acks/{ident}", "flow", "flow/**", "weights", "control", "stats/replay/*"],
            query=["weights/latest", "act", "act/**"],
            token=[f"alive/actor/{ident}"],
            watch=["alive/inference/*"],  # remote mode picks a live inference server (actor.remote.ServerSet)
        )
    table = {
        "replay": Grants(
            put=["acks/*", "flow", "flow/**", "stats/replay/*"],
            # stats/learner/*: the learner's newest version bounds the actors' policy versions (replay.senders)
            sub=["transitions/*", "control", "stats/learner/*"],
            answer=["sample"],
            token=["alive/replay/*"],
        ),
        "learner": Grants(
            put=["weights", "stats/learner/*"],
            sub=["control"],
            query=["sample"],
            answer=["weights/latest"],
            token=["alive/learner/*"],
        ),
        "inference": Grants(
            put=["stats/inference/*"],
            sub=["weights", "control"],
            query=["weights/latest"],
            answer=["act", "act/**"],
            token=["alive/inference/*"],
        ),
        "operator": Grants(put=["control"], sub=["stats/**"], watch=["alive/**"]),
    }
    if user not in table:
        raise SecurityError(f"unknown Zenoh user {user!r}: one of {', '.join(ROLE_USERS)} or actor-<id>")
    return table[user]


def _rules_for(user: str, prefix: str) -> list[dict[str, Any]]:
    """The allow rules of one user, as seen by the router (ingress = from that user, egress = to it)."""
    g = grants(user)

    def keys(rel: list[str]) -> list[str]:
        return [f"{prefix}/{k}" for k in rel]

    wanted = [
        ("in-put", ["put", "delete"], "ingress", g.put),
        ("out-put", ["put", "delete"], "egress", g.sub),
        ("in-sub", ["declare_subscriber"], "ingress", g.sub),
        ("in-query", ["query"], "ingress", g.query),
        ("out-reply", ["reply"], "egress", g.query),
        ("in-answer", ["declare_queryable", "reply"], "ingress", g.answer),
        ("out-query", ["query"], "egress", g.answer),
        ("in-token", ["liveliness_token"], "ingress", g.token),
        ("in-watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", g.watch),
        ("out-watch", ["reply"], "egress", g.watch),
        ("out-declarations", _DECLARATIONS, "egress", ["**"]),
    ]
    return [
        {
            "id": f"{user}:{name}",
            "messages": msgs,
            "flows": [flow],
            "permission": "allow",
            "key_exprs": keys(rel),
        }
        for name, msgs, flow, rel in wanted
        if rel
    ]


def access_control(run: str, actor_ids: list[str]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject and policy per user.

    ``run`` is the run name the rules cover (``*``: any run). A subject matches a connection only when both
    its usrpwd user name and its client certificate's common name are the user's."""
    prefix = f"asrse3/{run if run == '*' else check_chunk(run, 'run name')}"
    users = [*ROLE_USERS, *(actor_user(i) for i in actor_ids)]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for user in users:
        own = _rules_for(user, prefix)
        rules += own
        subjects.append({"id": user, "usernames": [user], "cert_common_names": [user]})
        policies.append({"id": user, "rules": [r["id"] for r in own], "subjects": [user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(secrets_dir: Path, run: str, actor_ids: list[str], listen: str) -> dict[str, Any]:
    """The secure router's Zenoh config: TLS-only listener, mutual TLS, usrpwd dictionary, the ACL."""
    if not listen.startswith("tls/"):
        raise SecurityError(f"the secure router listens on tls/ only, got {listen!r}")
    d = Path(secrets_dir)
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(d / "ca.pem"),
                    "listen_certificate": str(d / "router.pem"),
                    "listen_private_key": str(d / "router.key"),
                    "enable_mtls": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": str(d / "users.txt")}},
            "shared_memory": {"enabled": False},
        },
        "access_control": access_control(run, actor_ids),
    }


def router_config_json5(secrets_dir: Path, run: str, actor_ids: list[str], listen: str) -> str:
    """``router_config`` as the text of a json5 file (plain JSON is valid json5)."""
    header = "// Secure asrse3 router (docs/security.md), generated by common/security.py: regenerate, do not edit.\n"
    return header + json.dumps(router_config(secrets_dir, run, actor_ids, listen), indent=2) + "\n"


def _read_secret(path: Path, what: str) -> str:
    try:
        data = path.read_bytes()[: MAX_PASSWORD_BYTES + 1]
    except OSError as exc:
        raise SecurityError(f"{what}: cannot read {path} ({exc.strerror}); see docs/security.md") from None
    if len(data) > MAX_PASSWORD_BYTES:
        raise SecurityError(f"{what}: {path} is larger than {MAX_PASSWORD_BYTES} bytes")
    secret = data.decode("utf-8", "replace").strip()
    if not secret:
        raise SecurityError(f"{what}: {path} is empty")
    return secret


def credentials(security_cfg: Any) -> tuple[str, str]:
    """This process's (user, password): user from the config or ``ASRSE3_ZENOH_USER``; password from
    ``ASRSE3_ZENOH_PASSWORD``, the file in ``ASRSE3_ZENOH_PASSWORD_FILE`` or ``<dir>/<user>.password``."""
    user = security_cfg.user or os.environ.get(ENV_USER, "")
    if not user:
        raise SecurityError(
            "transport.security.user is empty: set it (replay, learner, operator, inference or actor-<id>) "
            f"or export {ENV_USER}"
        )
    check_chunk(user, "transport.security.user")
    if os.environ.get(ENV_PASSWORD):
        return user, os.environ[ENV_PASSWORD]
    if os.environ.get(ENV_PASSWORD_FILE):
        return user, _read_secret(Path(os.environ[ENV_PASSWORD_FILE]), f"password of {user}")
    if not security_cfg.dir:
        raise SecurityError(
            f"no password for {user}: set transport.security.dir, {ENV_PASSWORD_FILE} or {ENV_PASSWORD}"
        )
    return user, _read_secret(Path(security_cfg.dir) / f"{user}.password", f"password of {user}")


def _existing(path: Path, what: str) -> str:
    if not path.is_file():
        raise SecurityError(f"{what}: {path} does not exist (make it with `asrse3 certs`, docs/security.md)")
    return str(path)


RUN_SECRET_USER = "run"


def run_secret_path(run_root: Path) -> Path:
    """Where ``asrse3 train`` keeps the run's Zenoh user/password (its folder 0700, the file 0600)."""
    return Path(run_root) / "secret" / "zenoh-users"


def make_run_secret(path: Path) -> Path:
    """Write a fresh per-run usrpwd dictionary ``run:<random>`` at ``path``, readable by its owner only.

    Every role of a one-host run presents that user/password and requires it of every peer (the same
    file is both), so another local user, who cannot read it, can neither join the run's Zenoh sessions nor
    read or command anything in them, although they listen on 127.0.0.1 (docs/security.md)."""
    path = Path(path)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path.parent, 0o700)
    tmp = path.with_name(path.name + ".new")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{RUN_SECRET_USER}:{secrets.token_hex(32)}\n")
    os.replace(tmp, path)
    return path


def apply_run_secret(conf: Any, path: str) -> None:
    """Add the run secret of ``path`` (``make_run_secret``) to ``conf``: presented and required (usrpwd)."""
    text = _read_secret(Path(path), "the run's Zenoh secret (transport.run_secret)")
    user, _, password = text.partition(":")
    if user != RUN_SECRET_USER or not password:
        raise SecurityError(
            f"{path} is not a run secret ({RUN_SECRET_USER}:<password>); restart asrse3 train"
        )
    auth = {"user": user, "password": password, "dictionary_file": str(path)}
    conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))


def apply_client_security(conf: Any, transport_cfg: Any) -> None:
    """Add TLS (CA, own certificate and key) and user/password to ``conf``, a role's ``zenoh.Config``.

    The secure profile is client mode over ``tls/`` endpoints only, shared memory off; anything else is an
    error."""
    sec = transport_cfg.security
    if transport_cfg.mode != "client":
        raise SecurityError(
            f"transport.security.enabled needs transport.mode client, got {transport_cfg.mode!r}"
        )
    plain = [e for e in transport_cfg.connect if not str(e).startswith("tls/")]
    if plain or not transport_cfg.connect:
        raise SecurityError(
            f"transport.connect must list tls/ endpoints only in the secure profile, got {plain}"
        )
    user, password = credentials(sec)
    d = Path(sec.dir)
    tls = {
        "root_ca_certificate": _existing(d / "ca.pem", "CA certificate"),
        "connect_certificate": _existing(d / f"{user}.pem", f"certificate of {user}"),
        "connect_private_key": _existing(d / f"{user}.key", f"private key of {user}"),
        "enable_mtls": True,
    }
    conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    conf.insert_json5(
        "transport/shared_memory/enabled", "false"
    )  # it would bypass TLS between local processes
