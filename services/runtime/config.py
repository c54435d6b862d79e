"""Zenoh options of a service: command-line flags, validated once, and the zenoh.Config.

Every service takes the same flags:

    --zenoh-config FILE.json5   a Zenoh configuration file, or a shipped one by name
                                (deploy/zenoh/<name>.json5)
    --mode client|peer|router   the session mode (a service: client; `taskpref router`: router)
    --connect ENDPOINT          an endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)
    --listen ENDPOINT           an endpoint to listen on (repeatable)
    --robot NAME                the robot's name, the second chunk of every key
    --connect-timeout SECONDS   keep trying to reach the router this long (default 0: fail
                                at once), for services started together with their router
    --secure DIR                the secure profile made by `taskpref secure init`: mutual TLS
                                with the certificate of --role, tls/ endpoints only
    --role NAME                 the role whose certificate to show (services/runtime/roles.py;
                                default: the service's own)
    --certificate NAME          under --secure, the component's own certificate
                                (DIR/<role>@NAME.pem, `taskpref secure issue`) in place of
                                its role's: whose streams it signs (signed.py)

`build_config` starts from the file (or zenoh's defaults; under --secure, DIR/<role>.json5
with its TLS files found in DIR), then applies the flags on top:
a flag replaces what the file says. What is left unset gets the defaults that work in
containers and CI: multicast scouting off (unless the file turns it on explicitly), a client
or peer connects to the local router at tcp/127.0.0.1:7447, a router listens on
tcp/127.0.0.1:7447 and a peer on tcp/127.0.0.1:<any port> (loopback only: give
`--listen tcp/0.0.0.0:7447` to let other hosts in).

Timestamping: `ZenohBus` publishes through AdvancedPublishers with sample-miss detection,
which order samples by sequence number, so the session needs no timestamping (zenoh only
requires it for a cache *without* miss detection). A file may still turn it on.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, get_args

from taskpref.schemas.keys import check_name
from taskpref.schemas.shipped import zenoh_config_file
from taskpref.services.kit.boundary import DEFAULT_MAX_PAYLOAD, PayloadLimit
from taskpref.services.kit.defaults import DEFAULT_ROBOT

from .secure import DEFAULT_SECURE_PORT, SecureDir, tls_section

if TYPE_CHECKING:  # zenoh itself is imported when a config is built: the options come first
    import zenoh

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "DEFAULT_ROBOT",
    "MODES",
    "Mode",
    "ZenohOptions",
    "add_zenoh_arguments",
    "zenoh_options",
    "build_config",
    "check_endpoint",
]

Mode = Literal["client", "peer", "router"]
MODES: tuple[str, ...] = get_args(Mode)
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_PEER_LISTEN = "tcp/127.0.0.1:0"

# Link protocols of zenoh 1.x; those in _HOST_PORT address a host and a port.
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")
_SECURE = ("tls", "quic")  # the protocols that carry a certificate, so a role
_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z0-9+\-]+)/(?P<address>[^?#]+)(?:\?[^#]*)?(?:#.*)?$")
_PORT = re.compile(r":(\d{1,5})$")
# While --connect-timeout runs: retry after 50 ms, then 100, 200, ... at most 500 ms apart.
_RETRY = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}


def check_endpoint(option: str, endpoint: str) -> str:
    """`proto/address[?metadata][#config]`, e.g. tcp/127.0.0.1:7447; ValueError otherwise."""
    m = _ENDPOINT.match(endpoint)
    if m is None:
        raise ValueError(
            f"{option} {endpoint!r}: an endpoint is <protocol>/<address>,"
            f" e.g. {DEFAULT_ROUTER_ENDPOINT}"
        )
    proto, address = m["proto"], m["address"]
    if proto not in PROTOCOLS:
        raise ValueError(
            f"{option} {endpoint!r}: unknown protocol {proto!r}; known: {', '.join(PROTOCOLS)}"
        )
    if proto in _HOST_PORT:
        port = _PORT.search(address)
        if port is None or int(port[1]) > 65535 or not address[: port.start()]:
            raise ValueError(
                f"{option} {endpoint!r}: a {proto} endpoint is {proto}/<host>:<port>,"
                f" e.g. {DEFAULT_ROUTER_ENDPOINT}"
            )
    return endpoint


@dataclass(frozen=True)
class ZenohOptions:
    """How a process joins the Zenoh network; validated on construction.

    mode None means: the config file's mode, else "client".
    Empty connect / listen mean: the file's endpoints, else the defaults of the module doc.
    """

    config_path: Path | None = None
    mode: Mode | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    robot: str = DEFAULT_ROBOT
    connect_timeout_s: float = 0.0
    max_payload: int = DEFAULT_MAX_PAYLOAD
    secure: Path | None = None  # a `taskpref secure init` directory
    role: str | None = None  # whose certificate under `secure`
    certificate: str | None = None  # under `secure`, the component's own (DIR/<role>@<it>.pem)

    def __post_init__(self):
        if self.config_path is not None:
            object.__setattr__(self, "config_path", Path(self.config_path))
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"--mode {self.mode!r}: must be one of {', '.join(MODES)}")
        object.__setattr__(self, "connect", _endpoints("--connect", self.connect))
        object.__setattr__(self, "listen", _endpoints("--listen", self.listen))
        try:
            check_name("robot", self.robot)
        except ValueError as exc:
            raise ValueError(f"--robot: {exc}") from None
        if not 0 <= self.connect_timeout_s < float("inf"):
            raise ValueError(
                f"--connect-timeout {self.connect_timeout_s!r}: must be a number of seconds >= 0"
            )
        PayloadLimit(self.max_payload)  # ValueError names --max-payload
        if self.secure is not None:
            self._check_secure()

    def _check_secure(self) -> None:
        if self.config_path is not None:
            raise ValueError(f"--zenoh-config {self.config_path} and --secure {self.secure}:"
                             " give one (--secure makes the whole configuration)")
        if self.role is None:
            raise ValueError(f"--secure {self.secure}: give --role")
        if self.certificate is not None:
            try:
                check_name("certificate", self.certificate)
            except ValueError as exc:
                raise ValueError(f"--certificate: {exc}") from None
        object.__setattr__(self, "secure", Path(self.secure))
        for option, endpoints in (("--connect", self.connect), ("--listen", self.listen)):
            for e in endpoints:
                if e.split("/", 1)[0] not in _SECURE:
                    raise ValueError(f"{option} {e}: --secure takes {' or '.join(_SECURE)}/"
                                     f" endpoints only (e.g. tls/localhost:{DEFAULT_SECURE_PORT})")
        SecureDir(self.secure).check_role(self.role, self.robot, self.certificate)

    @property
    def payload_limit(self) -> PayloadLimit:
        return PayloadLimit(self.max_payload)

    def describe(self) -> str:
        """One line for a service's start-up log."""
        parts = [f"mode {self.mode or 'client'}", f"robot {self.robot}"]
        if self.config_path is not None:
            parts.append(f"config {self.config_path}")
        if self.secure is not None:
            parts.append(f"secure {self.secure} as {self.role}"
                         + ("" if self.certificate is None else f"/{self.certificate}"))
        if self.connect:
            parts.append("connect " + ",".join(self.connect))
        if self.listen:
            parts.append("listen " + ",".join(self.listen))
        return ", ".join(parts)


def _endpoints(option: str, endpoints: Iterable[str]) -> tuple[str, ...]:
    if isinstance(endpoints, str):
        endpoints = (endpoints,)
    return tuple(check_endpoint(option, e) for e in endpoints)


def add_zenoh_arguments(
    parser: argparse.ArgumentParser, *, default_mode: Mode = "client", role: str | None = None
) -> argparse.ArgumentParser:
    """Add the Zenoh flags to `parser`; read them back with `zenoh_options(args)`.

    role: the process's role under --secure (services/runtime/roles.py), --role's default."""
    if default_mode not in MODES:
        raise ValueError(f"default_mode {default_mode!r}: must be one of {', '.join(MODES)}")
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--zenoh-config", metavar="FILE.json5", type=zenoh_config_file, default=None,
        help="a Zenoh configuration file, or a shipped one by name (e.g. client, router:"
             " deploy/zenoh/); the flags below override it",
    )
    group.add_argument(
        "--mode", choices=MODES, default=None,
        help=f"session mode (default: the config file's, else {default_mode})",
    )
    group.add_argument(
        "--connect", metavar="ENDPOINT", action="append", default=[],
        help=f"endpoint to connect to, repeatable (a client's default: {DEFAULT_ROUTER_ENDPOINT},"
        " the local router)",
    )
    listen_default = (
        f"default {DEFAULT_ROUTER_ENDPOINT}, loopback only" if default_mode == "router"
        else f"a client listens on nothing; a router's default: {DEFAULT_ROUTER_ENDPOINT},"
        " loopback only"
    )
    group.add_argument(
        "--listen", metavar="ENDPOINT", action="append", default=[],
        help=f"endpoint to listen on, repeatable ({listen_default};"
        " --listen tcp/0.0.0.0:7447 opens it to other hosts)",
    )
    group.add_argument(
        "--robot", metavar="NAME", default=DEFAULT_ROBOT,
        help=f"the robot's name, a key chunk: taskpref/<robot>/... (default {DEFAULT_ROBOT})",
    )
    group.add_argument(
        "--connect-timeout", metavar="SECONDS", type=float, default=0.0,
        help="keep trying to reach the --connect endpoints for this long before failing"
        " (default 0: fail at once)",
    )
    group.add_argument(
        "--max-payload", metavar="BYTES", type=int, default=DEFAULT_MAX_PAYLOAD,
        help="refuse received messages larger than this, before decoding them"
        f" (default {DEFAULT_MAX_PAYLOAD})",
    )
    group.add_argument(
        "--secure", metavar="DIR", type=Path, default=None,
        help="the secure profile of `taskpref secure init DIR`: mutual TLS with this role's"
        " certificate, tls/ endpoints (the router's ACL says what the role may do)",
    )
    group.add_argument(
        "--role", metavar="NAME", default=role,
        help="under --secure, the role whose certificate to show"
        + (f" (default {role})" if role else ""),
    )
    group.add_argument(
        "--certificate", metavar="NAME", default=None,
        help="under --secure, this component's own certificate DIR/<role>@NAME.pem (`taskpref"
        " secure issue DIR --role ROLE --name NAME`): its streams are its own, not the"
        " role's (docs/architecture.md, \"Whose stream\")",
    )
    parser.set_defaults(_zenoh_default_mode=default_mode)
    return parser


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    """The validated options of parsed `args`; ValueError names the bad option and value.

    The config file is read here too, so a missing or malformed file fails at start-up.
    """
    default_mode = getattr(args, "_zenoh_default_mode", "client")
    path = args.zenoh_config
    file_mode = _file_mode(_load(path)) if path is not None else None
    mode = args.mode or file_mode or default_mode
    return ZenohOptions(
        config_path=path,
        mode=mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        robot=args.robot,
        connect_timeout_s=args.connect_timeout,
        max_payload=getattr(args, "max_payload", DEFAULT_MAX_PAYLOAD),
        secure=getattr(args, "secure", None),
        role=getattr(args, "role", None),
        certificate=getattr(args, "certificate", None),
    )


def build_config(options: ZenohOptions) -> zenoh.Config:
    """The zenoh.Config of `options`: the file (or defaults), the flags on top, safe defaults."""
    import zenoh

    if options.secure is not None:
        config = _secure_config(SecureDir(options.secure), options.role, options.certificate)
    elif options.config_path is not None:
        config = _load(options.config_path)
    else:
        config = zenoh.Config()
    defaults = zenoh.Config()

    def unset(key: str) -> bool:
        return config.get_json(key) == defaults.get_json(key)

    def insert(option: str, key: str, value) -> None:
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"{option} {value!r}: zenoh refuses it: {_first_line(exc)}") from None

    if options.mode is not None:
        insert("--mode", "mode", options.mode)
    elif unset("mode"):
        insert("--mode", "mode", "client")
    mode = json.loads(config.get_json("mode"))

    if options.connect:
        insert("--connect", "connect/endpoints", list(options.connect))
    elif mode in ("client", "peer") and _no_endpoints(config.get_json("connect/endpoints")):
        insert("--connect", "connect/endpoints", [DEFAULT_ROUTER_ENDPOINT])

    if options.connect_timeout_s > 0:
        insert("--connect-timeout", "connect/timeout_ms", round(options.connect_timeout_s * 1000))
        insert("--connect-timeout", "connect/retry", _RETRY)

    if options.listen:
        insert("--listen", "listen/endpoints", list(options.listen))
    elif unset("listen/endpoints"):
        if mode == "router":
            insert("--listen", "listen/endpoints", [DEFAULT_ROUTER_ENDPOINT])
        elif mode == "peer":
            insert("--listen", "listen/endpoints", [DEFAULT_PEER_LISTEN])

    if unset("scouting/multicast/enabled"):
        insert("scouting", "scouting/multicast/enabled", False)
    return config


def _secure_config(d: SecureDir, role: str, certificate: str | None = None) -> zenoh.Config:
    """DIR/<role>.json5, its TLS files those in DIR now (the directory may have moved); the file's
    other TLS settings stay."""
    config = _load(d.config(role))
    for key, value in tls_section(d, role, certificate).items():
        config.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return config


def _load(path: Path) -> zenoh.Config:
    import zenoh

    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ValueError(f"--zenoh-config {path}: {_first_line(exc)}") from None


def _file_mode(config: zenoh.Config) -> str | None:
    return json.loads(config.get_json("mode"))


def _no_endpoints(value: str) -> bool:
    endpoints = json.loads(value)
    if isinstance(endpoints, dict):  # per-mode form: {"router": [...], "peer": [...]}
        return not any(endpoints.values())
    return not endpoints


def _first_line(exc: Exception) -> str:
    """zenoh's message, on one line, without the Rust source location it appends."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()
    where, what = re.search(r"-->\s*(\d+):(\d+)", text), re.search(r"^\s*=\s*(.+)$", text, re.M)
    if where and what:  # a json5 parse error, drawn over several lines
        return f"line {where[1]}, column {where[2]}: {what[1].strip()}"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__
