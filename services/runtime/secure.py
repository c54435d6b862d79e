"""The secure profile's directory: a CA, a certificate per role, the Zenoh configs that use them.

    DIR/ca.pem                   the CA every router and service trusts
    DIR/ca-key.pem               the CA's key: only `taskpref secure init` needs it; keep it
                                 off the hosts
    DIR/router.pem, -key.pem     the routers' certificate (common name "router"; the hosts'
                                 names and addresses, localhost and 127.0.0.1 as its names)
    DIR/<role>.pem, -key.pem     one per role of schemas/topology.py (common name: the
                                 role)
    DIR/<role>@<name>.pem, -key.pem
                                 a component's own (`taskpref secure issue`): common name
                                 the role (the ACL's), the SAN URI taskpref:<role>/<name>
                                 (whose streams it signs: signed.py)
    DIR/router.json5             a router: mutual TLS on tls/ endpoints, the ACL by role
    DIR/<role>.json5             a client of its host's router (tls/localhost:7447), mutual TLS
    DIR/secure.json              what it was made for: the robot, the hosts

`--secure DIR --role NAME` (services/runtime/config.py) starts from DIR/<NAME>.json5 and
points its TLS files at DIR, wherever DIR is now (`--certificate C`: DIR/<NAME>@C.pem);
`check_role` refuses, before any session opens, a directory without the role's files, a
certificate whose common name is not the role (or naming another component), one the CA
did not sign, or one out of its validity dates.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from pathlib import Path

from .roles import ROUTER, access_control, role_names

__all__ = ["SecureDir", "DEFAULT_SECURE_PORT", "router_config", "client_config", "tls_section"]

DEFAULT_SECURE_PORT = 7447
MANIFEST = "secure.json"


@dataclass(frozen=True)
class SecureDir:
    """Where a secure profile's files are (nothing is read on construction)."""

    path: Path

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path).resolve())

    @property
    def ca(self) -> Path:
        return self.path / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.path / "ca-key.pem"

    def cert(self, role: str, name: str | None = None) -> Path:
        return self.path / f"{_stem(role, name)}.pem"

    def key(self, role: str, name: str | None = None) -> Path:
        return self.path / f"{_stem(role, name)}-key.pem"

    def config(self, role: str) -> Path:
        return self.path / f"{role}.json5"

    @property
    def manifest(self) -> Path:
        return self.path / MANIFEST

    def robot(self) -> str:
        """The robot the directory's ACL was made for."""
        try:
            return json.loads(self.manifest.read_text())["robot"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"--secure {self.path}: {self.manifest.name}: cannot read the"
                             f" robot's name ({exc}); make the directory with"
                             " `taskpref secure init`") from None

    def check_role(self, role: str, robot: str, name: str | None = None) -> None:
        """ValueError naming the file and what is wrong, unless DIR serves `role` of `robot`
        (with component `name`'s own certificate if given)."""
        from cryptography.exceptions import InvalidSignature
        from cryptography.x509.oid import NameOID

        from .signed import identity_of

        where = f"--secure {self.path}"
        if not self.path.is_dir():
            raise ValueError(f"{where}: no such directory (make it with `taskpref secure init`)")
        if role not in role_names():
            raise ValueError(f"--role {role!r}: no such role; known: {', '.join(role_names())}")
        for path in (self.ca, self.cert(role, name), self.key(role, name), self.config(role)):
            if not path.is_file():
                raise ValueError(f"{where}: {path.name} is missing (role {role}"
                                 + ("" if name is None else
                                    f"; make it with `taskpref secure issue {self.path}"
                                    f" --role {role} --name {name}`") + ")")
        made_for = self.robot()
        if made_for != robot:
            raise ValueError(f"{where}: made for robot {made_for!r}, not {robot!r}: its"
                             " routers allow that robot's keys only (give --robot"
                             f" {made_for}, or `taskpref secure init` another directory)")
        ca = _load_cert(self.ca)
        path = self.cert(role, name)
        cert = _load_cert(path)
        names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        if names != [role]:
            raise ValueError(f"{where}: {path.name}: common name {names}, not"
                             f" [{role!r}]: the routers take a process's role from it")
        wanted = role if name is None else f"{role}/{name}"
        if identity_of(cert) != wanted:
            raise ValueError(f"{where}: {path.name} names component {identity_of(cert)!r},"
                             f" not {wanted!r}")
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature) as exc:
            raise ValueError(f"{where}: {path.name} is not signed by"
                             f" {self.ca.name} ({exc or type(exc).__name__})") from None
        now = dt.datetime.now(dt.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise ValueError(f"{where}: {path.name} is valid from"
                             f" {cert.not_valid_before_utc:%Y-%m-%d} to"
                             f" {cert.not_valid_after_utc:%Y-%m-%d}, not now")


def _stem(role: str, name: str | None) -> str:
    return role if name is None else f"{role}@{name}"


def _load_cert(path: Path):
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise ValueError(f"{path}: not a PEM certificate ({exc})") from None


def tls_section(d: SecureDir, role: str, name: str | None = None) -> dict:
    """transport/link/tls of a process of `role` (component `name`'s own certificate if
    given): its certificate both ways, mutual TLS."""
    return {
        "root_ca_certificate": str(d.ca),
        "listen_certificate": str(d.cert(role, name)),
        "listen_private_key": str(d.key(role, name)),
        "connect_certificate": str(d.cert(role, name)),
        "connect_private_key": str(d.key(role, name)),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def router_config(d: SecureDir, robot: str) -> dict:
    """A router: tls/ on every interface, mutual TLS, the ACL of the role table."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{DEFAULT_SECURE_PORT}"]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "timestamping": {"enabled": True},
        "transport": {"link": {"tls": tls_section(d, ROUTER)}},
        "access_control": access_control(robot),
    }


def client_config(d: SecureDir, role: str) -> dict:
    """A service of `role`: a client of its host's router over mutual TLS."""
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/localhost:{DEFAULT_SECURE_PORT}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_section(d, role)}},
    }
