"""Authenticated V2V messages: a run authority, vehicle certificates, signed envelopes.

Trust model (after IEEE 1609.2 / ETSI TS 103 097, much simplified): a run authority key signs
one certificate per vehicle (run id, vehicle id, public key, validity). Agents get their key and
certificate at spawn. Every V2V message leaves in a `Signed` envelope: the sender's certificate,
the episode, the message bytes, and an ECDSA P-256 / SHA-256 signature over (run, episode,
message). A receiver verifies the certificate chain (cached per certificate) and the signature
before the message reaches the vehicle core. Failures are rejected and counted by reason:
unsigned, bad-certificate (not signed by this run's authority), expired, wrong-run,
sender-not-certified (the message's sender is not the certificate's vehicle), bad-signature
(tampered), replay (another episode, or a tick outside the accepted window).

Why ECDSA P-256: it is the curve of 1609.2 / TS 103 097, and OpenSSL's P-256 (through the
`cryptography` package) signed and verified faster here than its Ed25519 (measured: see the
README). The vehicle core never sees any of this; an agent's co-hosted vehicles exchange
messages in memory and are not re-verified.
"""

from __future__ import annotations

import time
from pathlib import Path

import msgspec
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from .errors import UserError

_ECDSA = ec.ECDSA(hashes.SHA256())
TICK_WINDOW = 3            # a message older than this many ticks is a replay
WORLD = -1                 # the certificate holder id of the world (world.key, world.cert)


class SecurityError(UserError, ValueError):
    """Missing, corrupt or expired key material (a clear line for the user)."""


class CertBody(msgspec.Struct, array_like=True, frozen=True):
    run: str
    vehicle: int
    public_key: bytes        # DER SubjectPublicKeyInfo
    not_before: float        # unix seconds
    not_after: float


class Certificate(msgspec.Struct, array_like=True, frozen=True):
    body: bytes              # msgpack of CertBody
    signature: bytes         # by the run authority


class Signed(msgspec.Struct, array_like=True, frozen=True):
    cert: bytes              # msgpack of Certificate
    episode: int
    payload: bytes           # the V2V message bytes
    signature: bytes


_enc = msgspec.msgpack.Encoder()
_dec_body = msgspec.msgpack.Decoder(CertBody)
_dec_cert = msgspec.msgpack.Decoder(Certificate)
_dec_signed = msgspec.msgpack.Decoder(Signed)


def new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pub_der(key) -> bytes:
    return key.public_key().public_bytes(serialization.Encoding.DER,
                                         serialization.PublicFormat.SubjectPublicKeyInfo)


def issue(authority, run: str, vehicle: int, key, validity_s: float = 24 * 3600.0,
          now: float | None = None) -> bytes:
    """A certificate (bytes) for `vehicle`'s key, signed by the authority."""
    now = time.time() if now is None else now
    body = _enc.encode(CertBody(run, vehicle, _pub_der(key), now - 60.0, now + validity_s))
    return _enc.encode(Certificate(body, authority.sign(body, _ECDSA)))


def _signed_bytes(run: str, episode: int, payload: bytes) -> bytes:
    return _enc.encode((run, episode, payload))


class Signer:
    def __init__(self, run: str, key, cert: bytes):
        self.run, self.key, self.cert = run, key, cert

    def wrap(self, episode: int, payload: bytes) -> bytes:
        sig = self.key.sign(_signed_bytes(self.run, episode, payload), _ECDSA)
        return _enc.encode(Signed(self.cert, episode, payload, sig))


_CACHE = 4096          # certificates remembered, good and bad (a flood of new ones: cleared)


class Verifier:
    """Verifies envelopes of one run against its authority's public key. The cheap checks come
    first (`envelope`, then the caller's own on the message), the certificate (cached, rejected
    ones too) and the signature last (`check`)."""

    def __init__(self, run: str, authority_public):
        self.run = run
        self.authority = authority_public
        self._certs: dict[bytes, tuple[CertBody, object]] = {}
        self._bad: set[bytes] = set()

    def _cert(self, raw: bytes) -> tuple[CertBody, object]:
        hit = self._certs.get(raw)
        if hit is not None:
            return hit
        if raw in self._bad:
            raise RejectedMessage("bad-certificate")
        try:
            cert = _dec_cert.decode(raw)
            self.authority.verify(cert.signature, cert.body, _ECDSA)
            body = _dec_body.decode(cert.body)
            pub = serialization.load_der_public_key(body.public_key)
        except (msgspec.DecodeError, InvalidSignature, ValueError, TypeError):
            if len(self._bad) > _CACHE:
                self._bad.clear()
            self._bad.add(raw)
            raise RejectedMessage("bad-certificate") from None
        if len(self._certs) > _CACHE:
            self._certs.clear()
        self._certs[raw] = (body, pub)
        return body, pub

    @staticmethod
    def envelope(data: bytes) -> Signed:
        """The envelope, decoded but not verified; raises RejectedMessage("unsigned")."""
        try:
            return _dec_signed.decode(data)
        except msgspec.DecodeError:
            raise RejectedMessage("unsigned") from None

    def check(self, env: Signed, now: float | None = None) -> int:
        """The vehicle the envelope's certificate certifies, once certificate and signature
        verify; raises RejectedMessage(reason)."""
        body, pub = self._cert(env.cert)
        now = time.time() if now is None else now
        if body.run != self.run:
            raise RejectedMessage("wrong-run")
        if not body.not_before <= now <= body.not_after:
            raise RejectedMessage("expired")
        try:
            pub.verify(env.signature, _signed_bytes(self.run, env.episode, env.payload), _ECDSA)
        except InvalidSignature:
            raise RejectedMessage("bad-signature") from None
        return body.vehicle

    def unwrap(self, data: bytes, episode: int, now: float | None = None) -> tuple[int, bytes]:
        """(certified vehicle, message bytes) of an envelope of `episode`; raises
        RejectedMessage(reason)."""
        env = self.envelope(data)
        if env.episode != episode:             # cheap: before any signature
            raise RejectedMessage("replay")
        return self.check(env, now), env.payload


def inner_payload(data: bytes) -> bytes:
    """The message inside a signed envelope (not verified), or `data` itself if unsigned."""
    try:
        return _dec_signed.decode(data).payload
    except (msgspec.DecodeError, msgspec.ValidationError):
        return data


class RejectedMessage(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


# -- key files ---------------------------------------------------------------------------------

def _files(keys: Path, holder: int) -> tuple[Path, Path]:
    """(key, certificate) files of a vehicle, or of the world (holder WORLD)."""
    stem = "world" if holder == WORLD else f"vehicle-{holder}"
    return Path(keys) / f"{stem}.key", Path(keys) / f"{stem}.cert"


def write_keys(out: Path, run: str, vehicles: list[int], validity_s: float = 24 * 3600.0) -> None:
    """authority.key/.pub, world.key/.cert and vehicle-<id>.key/.cert in `out` (keys PEM,
    PKCS#8, unencrypted, mode 0600)."""
    out.mkdir(parents=True, exist_ok=True)
    auth = new_key()
    _write_key(out / "authority.key", auth)
    (out / "authority.pub").write_bytes(auth.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    for v in (WORLD, *vehicles):
        k = new_key()
        kp, cp = _files(out, v)
        _write_key(kp, k)
        cp.write_bytes(issue(auth, run, v, k, validity_s))


def _write_key(path: Path, key) -> None:
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def key_kind(key) -> str:
    """'P-256', 'RSA', 'Ed25519', 'EC <curve>' or the class name: what a key is."""
    from cryptography.hazmat.primitives.asymmetric import ed448, ed25519, rsa
    if isinstance(key, (ec.EllipticCurvePrivateKey, ec.EllipticCurvePublicKey)):
        return "P-256" if isinstance(key.curve, ec.SECP256R1) else f"EC {key.curve.name}"
    for name, types in (("RSA", (rsa.RSAPrivateKey, rsa.RSAPublicKey)),
                        ("Ed25519", (ed25519.Ed25519PrivateKey, ed25519.Ed25519PublicKey)),
                        ("Ed448", (ed448.Ed448PrivateKey, ed448.Ed448PublicKey))):
        if isinstance(key, types):
            return name
    return type(key).__name__


def _p256(key, path: Path):
    """`key`, if it is an ECDSA P-256 key; SecurityError naming the file otherwise."""
    kind = key_kind(key)
    if kind != "P-256":
        raise SecurityError(f"{path}: {kind} key, not ECDSA P-256 (v2x-mass signs with P-256; "
                            "`v2x-mass keys create` makes such keys)")
    return key


def load_authority_public(path: Path):
    try:
        key = serialization.load_pem_public_key(Path(path).read_bytes())
    except FileNotFoundError:
        raise SecurityError(f"authority public key {path} not found") from None
    except (ValueError, TypeError):
        raise SecurityError(f"{path}: corrupt authority public key") from None
    return _p256(key, Path(path))


def load_signer(keys: Path, run: str, vehicle: int) -> Signer:
    """A vehicle's key and certificate from a keys folder, checked: an ECDSA P-256 key, a
    certificate issued by the folder's authority.pub for this run and vehicle, valid now, for
    this key."""
    kp, cp = _files(keys, vehicle)
    try:
        key = serialization.load_pem_private_key(kp.read_bytes(), password=None)
    except FileNotFoundError:
        raise SecurityError(f"key {kp} not found") from None
    except (ValueError, TypeError):
        raise SecurityError(f"{kp}: corrupt private key") from None
    _p256(key, kp)
    authority = load_authority_public(Path(keys) / "authority.pub")
    try:
        raw = cp.read_bytes()
        cert = _dec_cert.decode(raw)
        body = _dec_body.decode(cert.body)
    except FileNotFoundError:
        raise SecurityError(f"certificate {cp} not found") from None
    except msgspec.DecodeError:
        raise SecurityError(f"{cp}: corrupt certificate") from None
    try:
        authority.verify(cert.signature, cert.body, _ECDSA)
    except InvalidSignature:
        raise SecurityError(f"{cp}: not issued by this run's authority "
                            f"({Path(keys) / 'authority.pub'})") from None
    now = time.time()
    if not body.not_before <= now <= body.not_after:
        raise SecurityError(f"{cp}: certificate expired or not yet valid "
                            f"(valid {body.not_before:.0f}..{body.not_after:.0f}, now {now:.0f})")
    if body.run != run or body.vehicle != vehicle:
        raise SecurityError(f"{cp}: certificate is for run {body.run!r} vehicle {body.vehicle}, "
                            f"not run {run!r} vehicle {vehicle}")
    if _pub_der(key) != body.public_key:
        raise SecurityError(f"{cp}: certificate does not match {kp.name}")
    return Signer(run, key, raw)


def describe(path: Path) -> dict:
    """What a key or certificate file holds (for `v2x-mass keys inspect`)."""
    p = Path(path)
    if p.is_dir():
        raise SecurityError(f"{p} is a folder: give one of its key or certificate files "
                            f"(e.g. {p / 'authority.pub'})")
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise SecurityError(f"{p} not found") from None
    if p.suffix == ".cert":
        try:
            body = _dec_body.decode(_dec_cert.decode(data).body)
        except msgspec.DecodeError:
            raise SecurityError(f"{p}: corrupt certificate") from None
        return {"file": str(p), "type": "certificate", "run": body.run, "vehicle": body.vehicle,
                "not_before": body.not_before, "not_after": body.not_after,
                "expired": not body.not_before <= time.time() <= body.not_after}
    if b"BEGIN CERTIFICATE" in data:          # a TLS certificate (`keys create`: tls-*.pem)
        from cryptography import x509
        try:
            c = x509.load_pem_x509_certificate(data)
        except ValueError:
            raise SecurityError(f"{p}: corrupt TLS certificate") from None
        nb, na = c.not_valid_before_utc.timestamp(), c.not_valid_after_utc.timestamp()
        return {"file": str(p), "type": "TLS certificate", "subject": c.subject.rfc4514_string(),
                "issuer": c.issuer.rfc4514_string(), "not_before": nb, "not_after": na,
                "expired": not nb <= time.time() <= na}
    if p.suffix == ".json" or p.name == "zenoh-users.txt":     # the access files (`access`)
        try:
            doc = msgspec.json.decode(data) if p.suffix == ".json" else None
        except msgspec.DecodeError:
            raise SecurityError(f"{p}: corrupt JSON") from None
        if isinstance(doc, dict) and "user" in doc:
            return {"file": str(p), "type": "Zenoh identity", "user": str(doc["user"])}
        return {"file": str(p), "type": "Zenoh access rules" if doc is not None
                else "Zenoh router's user list"}
    try:
        if b"PRIVATE" in data:
            kind, key = "private key", serialization.load_pem_private_key(data, password=None)
        else:
            kind, key = "public key", serialization.load_pem_public_key(data)
    except (ValueError, TypeError):
        raise SecurityError(f"{p}: corrupt key file") from None
    curve = key_kind(key)
    return {"file": str(p), "type": kind, "curve": curve, "usable": curve == "P-256"}
