"""A process that tries to publish into a secure system (tests/test_secure.py runs it).

    python tests/secure_intruder.py --connect tls/127.0.0.1:7447 --robot r --secure DIR \
        --role dialogue --key taskpref/r/s1/action --payload-b64 ... [--no-certificate]
        [--trust CA.pem]

With --secure DIR --role NAME it shows that role's certificate of DIR, as a service would
(the bus of services/runtime, AdvancedPublishers); --no-certificate shows none; --trust
CA.pem checks the router against another CA than DIR's (DIR made by another CA: the
router's certificate is then still trusted, its own is not); --cert/--key show another
certificate than the role's; --sign signs the message's epoch with the certificate shown,
as a service's writer does (services/runtime/signed.py); --sessions N publishes it once for
each of N new sessions (<session>-0, ..., each on its own key), at once. It publishes the
payload --count times (--plain: with plain puts, no publisher declared), lets its heartbeats
go out for a second, and prints one JSON line: whether a session opened, and the error if
not. Exit 0 either way.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
import time

from taskpref.services.runtime import ZenohBus, ZenohOptions, build_config


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--robot", required=True)
    p.add_argument("--secure", required=True)
    p.add_argument("--role", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--payload-b64", required=True)
    p.add_argument("--count", type=int, default=3)
    p.add_argument("--no-certificate", action="store_true")
    p.add_argument("--trust", default=None)
    p.add_argument("--cert", default=None)
    p.add_argument("--key-file", default=None)
    p.add_argument("--plain", action="store_true")
    p.add_argument("--sign", action="store_true")
    p.add_argument("--sessions", type=int, default=0)
    args = p.parse_args()
    import zenoh

    config = build_config(ZenohOptions(secure=args.secure, role=args.role, robot=args.robot,
                                       connect=(args.connect,)))
    if args.no_certificate:
        tls = json.loads(config.get_json("transport/link/tls"))
        config.insert_json5("transport/link/tls", json.dumps(
            {"root_ca_certificate": tls["root_ca_certificate"]}))
    if args.cert is not None:
        for side in ("connect", "listen"):
            config.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(args.cert))
            config.insert_json5(f"transport/link/tls/{side}_private_key",
                                json.dumps(args.key_file))
    if args.trust is not None:
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(args.trust))
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        print(json.dumps({"opened": False, "error": str(exc).split(" at /", 1)[0]}))
        return 0
    with ZenohBus(session) as bus:
        payload = base64.b64decode(args.payload_b64)
        if args.sessions:
            for i in range(args.sessions):
                key, message = _renamed(args.key, payload, i)
                bus.publish(key, _signed(message, args) if args.sign else message)
            time.sleep(1.0)
            print(json.dumps({"opened": True}))
            return 0
        if args.sign:
            payload = _signed(payload, args)
        for _ in range(args.count):
            if args.plain:
                session.put(args.key, payload)
            else:
                bus.publish(args.key, payload)
            time.sleep(0.2)
        time.sleep(1.0)
    print(json.dumps({"opened": True}))
    return 0


def _renamed(key: str, payload: bytes, i: int) -> tuple[str, bytes]:
    """The key and message of session <its session>-<i>."""
    import msgspec
    from taskpref.schemas.messages import encode

    m = _decode(payload)
    session = f"{m.session}-{i}"
    parts = key.split("/")
    parts[2] = session
    return "/".join(parts), encode(msgspec.structs.replace(m, session=session))


def _decode(payload: bytes):
    from typing import Union

    import msgspec
    from taskpref.schemas.messages import ALL_MESSAGES

    return msgspec.json.decode(payload, type=Union[ALL_MESSAGES])  # noqa: UP007


def _signed(payload: bytes, args) -> bytes:
    import msgspec
    from taskpref.schemas.messages import encode
    from taskpref.services.runtime.secure import SecureDir
    from taskpref.services.runtime.signed import Signer

    d = SecureDir(args.secure)
    signer = Signer(args.cert or d.cert(args.role), args.key_file or d.key(args.role))
    m = _decode(payload)
    return encode(msgspec.structs.replace(m, proof=signer.proof(m.session, m.publisher, m.epoch)))


if __name__ == "__main__":
    sys.exit(main())
