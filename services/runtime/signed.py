"""Signed epochs: under the secure profile a publisher's stream is its certificate's.

Zenoh does not tell a subscriber which certificate a message came with, so a publisher
signs, once per session, (session, publisher, epoch) with its certificate's private key and
every message it publishes carries that signature and the certificate (schemas/messages.py,
`Proof`). A consumer (the learner) checks the proof against the CA once per (session,
publisher, epoch, proof) and takes the stream's identity from the certificate: the instance
it names (`taskpref secure issue --name`: a SAN URI taskpref:<role>/<name>, the identity
"<role>/<name>") or, for a role's own certificate, its role (the common name). Only the
holder of a certificate's key can sign a newer epoch in its name, so another component with a
valid certificate of the same role cannot supersede a stream, and a restarted one with the
same certificate goes on (docs/architecture.md, "Whose stream").

The signature binds the epoch, not each message: within an epoch the stream stays bound to
the Zenoh session that opened it, as without the profile (services/learner/session.py).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import threading
from pathlib import Path

import msgspec
from taskpref.schemas.messages import Message, Proof

__all__ = ["Signer", "Verifier", "identity_of", "signed_bytes", "URI_PREFIX"]

URI_PREFIX = "taskpref:"  # a component certificate's SAN: taskpref:<role>/<name>
MAX_KNOWN = 10_000  # proofs whose verdict is kept
_DOMAIN = "taskpref signed epoch 1"


def signed_bytes(session: str, publisher: str, epoch: int) -> bytes:
    """What a publisher signs for a session (a JSON array: unambiguous whatever the names)."""
    return msgspec.json.encode([_DOMAIN, session, publisher, epoch])


def identity_of(cert) -> str:
    """The identity a certificate names: "<role>/<name>" (its taskpref: SAN URI), else its
    common name (a role's own certificate)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        alt = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = [u for u in alt.get_values_for_type(x509.UniformResourceIdentifier)
                if u.startswith(URI_PREFIX)]
    except x509.ExtensionNotFound:
        uris = []
    if uris:
        return uris[0][len(URI_PREFIX):]
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    return names[0] if names else ""


class Signer:
    """A component's signatures of its epochs, made with its certificate's key (PEM files)."""

    def __init__(self, cert: Path, key: Path):
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        loaded = x509.load_pem_x509_certificate(Path(cert).read_bytes())
        self._der = loaded.public_bytes(serialization.Encoding.DER)
        self._key = serialization.load_pem_private_key(Path(key).read_bytes(), password=None)
        self.identity = identity_of(loaded)
        self._made: dict[tuple[str, str, int], Proof] = {}
        self._lock = threading.Lock()

    def proof(self, session: str, publisher: str, epoch: int) -> Proof:
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec

        which = (session, publisher, epoch)
        with self._lock:
            made = self._made.get(which)
            if made is None:
                signature = self._key.sign(signed_bytes(*which), ec.ECDSA(hashes.SHA256()))
                made = self._made[which] = Proof(certificate=self._der, signature=signature)
                while len(self._made) > MAX_KNOWN:
                    self._made.pop(next(iter(self._made)))
            return made


class Verifier:
    """Checks messages' proofs against the CA: `identity(m)` is the identity whose stream m
    is, or ValueError saying why m shows none."""

    def __init__(self, ca: Path):
        from cryptography import x509

        self._ca = x509.load_pem_x509_certificate(Path(ca).read_bytes())
        self._known: dict[tuple[str, str, int, bytes, bytes], str | ValueError] = {}
        self._lock = threading.Lock()
        self.checked = 0  # signatures checked (not found in the cache)

    def identity(self, m: Message) -> str:
        if not isinstance(m.proof, Proof):
            raise ValueError(f"{m.publisher or 'its publisher'}'s message carries no signed"
                             " epoch: under the secure profile a stream is its certificate's")
        p = m.proof
        which = (m.session, m.publisher, m.epoch, p.certificate, p.signature)
        with self._lock:
            known = self._known.get(which)
        if known is None:
            known = self._check(m.session, m.publisher, m.epoch, p)
            with self._lock:
                self.checked += 1
                self._known[which] = known
                while len(self._known) > MAX_KNOWN:
                    self._known.pop(next(iter(self._known)))
        if isinstance(known, ValueError):
            raise known
        return known

    def _check(self, session: str, publisher: str, epoch: int, p: Proof) -> str | ValueError:
        from cryptography import x509
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec

        fingerprint = hashlib.sha256(p.certificate).hexdigest()[:16]
        try:
            cert = x509.load_der_x509_certificate(p.certificate)
        except ValueError:
            return ValueError(f"its signed epoch's certificate ({fingerprint}) is not one")
        name = identity_of(cert)
        try:
            cert.verify_directly_issued_by(self._ca)
        except (ValueError, TypeError, InvalidSignature):
            return ValueError(f"its signed epoch's certificate ({name}, {fingerprint}) is"
                              " not the CA's")
        now = dt.datetime.now(dt.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            return ValueError(f"its signed epoch's certificate ({name}) is out of its"
                              " validity dates")
        key = cert.public_key()
        try:
            if not isinstance(key, ec.EllipticCurvePublicKey):
                raise InvalidSignature
            key.verify(p.signature, signed_bytes(session, publisher, epoch),
                       ec.ECDSA(hashes.SHA256()))
        except InvalidSignature:
            return ValueError(f"its epoch {epoch} is not signed by the certificate it shows"
                              f" ({name})")
        return name
