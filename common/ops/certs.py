"""``asrse3 certs``: everything a secure-profile deployment needs, in one folder (docs/security.md).

``asrse3 certs --out DIR --actors 2`` writes, with the ``cryptography`` package:

- ``ca.pem`` / ``ca.key``: a private certificate authority (keep ``ca.key`` off the role hosts);
- ``router.pem`` / ``router.key``: the router's TLS server certificate, valid for ``--router-host`` names and
  addresses (default ``localhost`` and ``127.0.0.1``);
- ``<user>.pem`` / ``<user>.key``: a client certificate per user (common name = user name) for mutual TLS;
- ``<user>.password``: a random password per user (users: ``replay``, ``learner``, ``operator``,
  ``inference`` and ``actor-<id>`` for each actor id);
- ``users.txt``: the router's ``user:password`` dictionary;
- ``router.json5``: the router's Zenoh config (TLS-only listener, mutual TLS, the dictionary, the default
  deny access-control policy of docs/design.md §11 for run ``--run``), for ``asrse3 router --zenoh-config``
  or ``zenohd -c``.

Private keys, passwords and the dictionary are written 0600. ``deploy/secure/make_certs.sh`` is the same
certificate recipe with the openssl command line, for hosts without the Python package.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import secrets
from pathlib import Path

from common.security import ROLE_USERS, SecurityError, actor_user, router_config_json5

VALID_DAYS = 825


def _write(path: Path, data: bytes, private: bool) -> None:
    """Write ``data`` to ``path``; a private file is created 0600 before anything is written to it."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key) -> bytes:  # noqa: ANN001 - an ec private key
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _sign(subject_cn: str, key, issuer_cn: str, ca_key, *, ca: bool, sans: list[str]):  # noqa: ANN001, ANN202
    """An X.509 certificate for ``key`` with common name ``subject_cn``, signed by ``ca_key``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject_cn)]))
        .issuer_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, issuer_cn)]))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if ca:
        usage = x509.KeyUsage(False, False, False, False, False, True, True, False, False)
        builder = builder.add_extension(usage, critical=True)
    else:
        names: list[x509.GeneralName] = []
        for s in sans:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(s)))
            except ValueError:
                names.append(x509.DNSName(s))
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        eku = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        builder = builder.add_extension(x509.ExtendedKeyUsage(eku), critical=False)
    return builder.sign(ca_key, hashes.SHA256())


def make_certs(out: Path, users: list[str], router_hosts: list[str]) -> None:
    """A CA, the router's server certificate and one client certificate per user, as PEM files in ``out``."""
    try:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ec
    except ImportError as exc:
        raise SystemExit(
            "asrse3 certs: the 'cryptography' package is missing; install it (.venv/bin/pip install "
            "cryptography) or run deploy/secure/make_certs.sh, which uses openssl"
        ) from exc
    out.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = _sign("asrse3-ca", ca_key, "asrse3-ca", ca_key, ca=True, sans=[])
    _write(out / "ca.key", _key_pem(ca_key), private=True)
    _write(out / "ca.pem", ca_cert.public_bytes(serialization.Encoding.PEM), private=False)
    for name in ["router", *users]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _sign(
            name, key, "asrse3-ca", ca_key, ca=False, sans=router_hosts if name == "router" else [name]
        )
        _write(out / f"{name}.key", _key_pem(key), private=True)
        _write(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)


def make_passwords(out: Path, users: list[str]) -> None:
    """A random password per user (``<user>.password``) and the router's ``users.txt`` dictionary."""
    lines = []
    for user in users:
        password = secrets.token_urlsafe(24)
        _write(out / f"{user}.password", password.encode() + b"\n", private=True)
        lines.append(f"{user}:{password}\n")
    _write(out / "users.txt", "".join(lines).encode(), private=True)


def certs_main(argv: list[str] | None = None) -> int:
    """``asrse3 certs --out DIR [--actors N | --actor-ids ...] [--run NAME] [--router-host H ...]``."""
    parser = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="asrse3 certs",
        description="make the CA, certificates, passwords and router config of the secure profile",
    )
    parser.add_argument("--out", required=True, type=Path, help="folder for the certificates and secrets")
    parser.add_argument("--actors", type=int, default=2, help="actor ids 0..N-1 get a user each (default 2)")
    parser.add_argument("--actor-ids", nargs="*", default=None, help="explicit actor ids instead of --actors")
    parser.add_argument("--run", default="*", help="run name the access-control policy covers (default: any)")
    parser.add_argument(
        "--router-host",
        action="append",
        default=[],
        help="DNS name or IP address of the router in its certificate (repeatable; default localhost, 127.0.0.1)",
    )
    parser.add_argument("--listen", default="tls/0.0.0.0:7447", help="the router's TLS listen endpoint")
    parser.add_argument(
        "--config-dir",
        type=Path,
        help="the folder the router reads these files from, when not --out (a Kubernetes Secret's mount: "
        "/etc/asrse3/credentials); router.json5 names its files there",
    )
    args = parser.parse_args(argv)
    ids = args.actor_ids if args.actor_ids is not None else [str(i) for i in range(args.actors)]
    try:
        users = [*ROLE_USERS, *(actor_user(i) for i in ids)]
    except ValueError as exc:
        raise SecurityError(f"--actor-ids: {exc}") from None
    make_certs(args.out, users, args.router_host or ["localhost", "127.0.0.1"])
    make_passwords(args.out, users)
    text = router_config_json5(args.config_dir or args.out.resolve(), args.run, ids, args.listen)
    _write(args.out / "router.json5", text.encode(), private=False)
    print(f"asrse3 certs: CA, router and {len(users)} user certificates and passwords in {args.out}")
    print(f"  router: asrse3 router --zenoh-config {args.out / 'router.json5'}")
    print("  roles:  security.enabled: true, security.dir: <folder with ca.pem and the role's own files>")
    return 0
