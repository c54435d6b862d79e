"""Make the secure profile: a CA, a certificate per role, the routers' and services' configs.

    taskpref secure init DIR --robot nemo --hosts robot.local,10.0.0.5,server.local

writes DIR (services/runtime/secure.py lists its files): a new CA, the routers' certificate
naming every --hosts name or address (and localhost, 127.0.0.1: services reach their own
host's router there), a certificate per role of services/runtime/roles.py with the role as
its common name, DIR/router.json5 (mutual TLS, the ACL by role: deny by default) and
DIR/<role>.json5 for the services. Copy DIR without ca-key.pem to every host; run each
process with `--secure DIR` (docs/operations.md, "The secure profile").

    taskpref secure issue DIR --role capture --name kitchen-1

adds a component's own certificate, DIR/capture@kitchen-1.pem and its key (DIR's CA signs
it: run it where ca-key.pem is): common name the role (what the ACL allows it), SAN URI
taskpref:capture/kitchen-1 (whose streams it signs). Run that component with `--secure DIR
--certificate kitchen-1`: no other capture, even with the role's certificate, can take its
streams over (docs/architecture.md, "Whose stream").
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

from taskpref.schemas.keys import check_name
from taskpref.services.runtime.signed import URI_PREFIX

if TYPE_CHECKING:
    from taskpref.services.runtime.secure import SecureDir

__all__ = ["add_arguments", "run", "init", "issue"]

HEADER = ("// Made by `taskpref secure init`; `--secure DIR` uses it (docs/operations.md,"
          " \"The secure profile\").\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("init", help="make a CA, the roles' certificates and the Zenoh configs",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("dir", type=Path, metavar="DIR", help="a new directory (or an empty one)")
    p.add_argument("--robot", required=True, help="the robot: the ACL allows its keys only")
    p.add_argument("--hosts", required=True, metavar="NAME,...", action="append",
                   help="the routers' host names or addresses, as the others connect to them"
                        " (comma-separated, repeatable)")
    p.add_argument("--days", type=int, default=365,
                   help="how long the certificates are valid (default 365; the CA ten times"
                        " that)")
    p = sub.add_parser("issue", help="add a component's own certificate (one capture, ...)",
                       description="Add DIR/<role>@<name>.pem and its key, signed by DIR's CA:"
                                   " the component's streams are then its own.")
    p.add_argument("dir", type=Path, metavar="DIR", help="a `taskpref secure init` directory"
                                                         " with its ca-key.pem")
    p.add_argument("--role", required=True, help="the component's role (its ACL row)")
    p.add_argument("--name", required=True, help="the component (e.g. kitchen-1): run it with"
                                                 " --certificate NAME")
    p.add_argument("--days", type=int, default=365, help="how long it is valid (default 365)")


def run(args: argparse.Namespace) -> int:
    from taskpref.services.runtime.roles import role_names

    if args.action == "issue":
        cert = issue(args.dir, args.role, args.name, days=args.days)
        print(f"secure: {cert}: {args.role}/{args.name}'s certificate; run it with --secure"
              f" {args.dir} --role {args.role} --certificate {args.name}")
        return 0

    hosts = [h.strip() for group in args.hosts for h in group.split(",") if h.strip()]
    made = init(args.dir, args.robot, hosts, days=args.days)
    print(f"secure: {made.path}: a CA, certificates for {', '.join(role_names())}, and"
          f" their Zenoh configs for robot {args.robot}; copy it to every host without"
          f" {made.ca_key.name}")
    return 0


def init(directory: Path, robot: str, hosts: list[str], *, days: int = 365) -> SecureDir:
    """Make the directory; ValueError (naming the option) if anything is wrong."""
    from taskpref.services.runtime.roles import ROUTER, role_names
    from taskpref.services.runtime.secure import MANIFEST, SecureDir, client_config, router_config

    try:
        check_name("robot", robot)
    except ValueError as exc:
        raise ValueError(f"--robot: {exc}") from None
    if not hosts:
        raise ValueError("--hosts: give the routers' host names or addresses")
    if days < 1:
        raise ValueError(f"--days {days}: must be at least 1")
    d = SecureDir(directory)
    if d.path.exists() and (not d.path.is_dir() or any(d.path.iterdir())):
        raise ValueError(f"{d.path}: exists and is not an empty directory; give a new one")
    d.path.mkdir(parents=True, exist_ok=True)
    ca_key, ca = _make_ca(robot, days * 10)
    _write_key(d.ca_key, ca_key)
    _write(d.ca, _pem(ca))
    names = ["localhost", "127.0.0.1", *hosts]
    for role in role_names():
        key, cert = _make_leaf(role, ca_key, ca, days, names if role == ROUTER else [])
        _write_key(d.key(role), key)
        _write(d.cert(role), _pem(cert))
        config = router_config(d, robot) if role == ROUTER else client_config(d, role)
        _write(d.config(role), (HEADER + json.dumps(config, indent=2) + "\n").encode())
    _write(d.path / MANIFEST, (json.dumps({"robot": robot, "hosts": hosts,
                                           "roles": list(role_names())}, indent=2)
                               + "\n").encode())
    return d


def issue(directory: Path, role: str, name: str, *, days: int = 365) -> Path:
    """DIR/<role>@<name>.pem and its key, signed by DIR's CA; ValueError naming the option."""
    from cryptography.hazmat.primitives import serialization
    from taskpref.services.runtime.roles import ROUTER, role_names
    from taskpref.services.runtime.secure import SecureDir, _load_cert

    d = SecureDir(directory)
    if role not in role_names() or role == ROUTER:
        raise ValueError(f"--role {role!r}: no such component role; known:"
                         f" {', '.join(r for r in role_names() if r != ROUTER)}")
    try:
        check_name("component", name)
    except ValueError as exc:
        raise ValueError(f"--name: {exc}") from None
    if days < 1:
        raise ValueError(f"--days {days}: must be at least 1")
    if not d.ca_key.is_file():
        raise ValueError(f"{d.path}: {d.ca_key.name} is missing: issue certificates where"
                         " `taskpref secure init` made the directory")
    if d.cert(role, name).exists():
        raise ValueError(f"{d.cert(role, name)}: exists; {role}/{name} has a certificate")
    ca = _load_cert(d.ca)
    ca_key = serialization.load_pem_private_key(d.ca_key.read_bytes(), password=None)
    key, cert = _make_leaf(role, ca_key, ca, days, [], uri=f"{URI_PREFIX}{role}/{name}")
    _write_key(d.key(role, name), key)
    _write(d.cert(role, name), _pem(cert))
    return d.cert(role, name)


# -- certificates (cryptography) -------------------------------------------------------------


def _make_ca(robot: str, days: int):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    common_name = f"taskpref {robot}"[:61] + " CA"  # at most 64 characters
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _make_leaf(role: str, ca_key, ca, days: int, names: list[str], uri: str | None = None):
    """A certificate for `role` (its common name); `names`: a router's DNS names and IPs;
    `uri`: a component's own name (services/runtime/signed.py).

    Every certificate may both accept and open TLS links (routers do both; a client's
    certificate is its identity towards the router)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    alt = [_general_name(n) for n in dict.fromkeys(names or [role])]
    if uri is not None:
        alt.append(x509.UniformResourceIdentifier(uri))
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
        .issuer_name(ca.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=False, crl_sign=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _general_name(name: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        pass
    try:
        return x509.DNSName(check_host(name))
    except ValueError as exc:
        raise ValueError(f"--hosts {name!r}: {exc}") from None


def check_host(name: str) -> str:
    labels = name.rstrip(".").split(".")
    if not all(label and len(label) <= 63 and label.replace("-", "").isalnum()
               and not label.startswith("-") for label in labels):
        raise ValueError("not a host name (letters, digits and '-' between dots) or an address")
    return name


def _pem(cert) -> bytes:
    from cryptography.hazmat.primitives.serialization import Encoding

    return cert.public_bytes(Encoding.PEM)


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write(path: Path, data: bytes) -> None:
    with open(path, "xb") as f:
        f.write(data)
