"""Mutual TLS for the links between hosts: a run's CA and one X.509 certificate per identity.

`keys create` (and `run`'s temporary keys) write, beside the usrpwd identities
(`v2x_mass.access`), a certificate authority of the run and one certificate per identity, its
common name the identity's name: `agent-<k>` per agent process, `recorder`, `router` (a relay)
and `world` (the world's router). An endpoint `tls/HOST:PORT` on `world`, `router`, `spawn` or
`record` makes that link mutual TLS (Zenoh `transport/link/tls`, `enable_mtls`): each side
presents its certificate and accepts only the run's CA. A router whose endpoints are all TLS
requires, per access-control subject, the certificate's common name AND the usrpwd user name
(a stolen password without the certificate, or the reverse, gets nothing), and a relay trusts
the world's router by its certificate (`world`), not only by its Zenoh id.

Certificates name identities, not hosts (hosts are not known when keys are made), so a client
does not check the router's host name (`verify_name_on_connect` off): it knows it reached a
holder of one of the run's certificates. The signed envelopes (`v2x_mass.security`) remain what
proves who wrote a message.

Files (in the keys folder; private keys PEM, PKCS#8, mode 0600):

    tls-ca.pem, tls-ca.key    the run's TLS certificate authority (P-256)
    tls-<name>.pem/.key       one identity's certificate (CN = name) and key
"""

from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path
from .errors import UserError

CA_CERT = "tls-ca.pem"
CA_KEY = "tls-ca.key"
WORLD = "world"          # the common name of the world's router


class TlsError(UserError, ValueError):
    """Missing TLS material for a tls/ endpoint (one clear line for the user)."""


def is_tls(endpoint: str) -> bool:
    return endpoint.startswith("tls/")


def all_tls(endpoints) -> bool:
    """Whether there are endpoints and each is TLS."""
    endpoints = list(endpoints)
    return bool(endpoints) and all(is_tls(e) for e in endpoints)


@dataclass(frozen=True)
class TlsFiles:
    """One identity's TLS material: the run's CA certificate, its certificate and key."""

    ca: Path
    cert: Path
    key: Path


def files(folder: Path, name: str) -> TlsFiles | None:
    """`name`'s TLS files in a keys folder, or None if the folder has none for it."""
    folder = Path(folder)
    f = TlsFiles(folder / CA_CERT, folder / f"tls-{name}.pem", folder / f"tls-{name}.key")
    return f if f.ca.is_file() and f.cert.is_file() and f.key.is_file() else None


def write_tls(out: Path, names, validity_s: float = 24 * 3600.0) -> None:
    """The run's TLS CA and one certificate per identity name, in `out`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    from .security import _write_key

    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=1), now + datetime.timedelta(seconds=validity_s)

    def subject(cn: str):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def cert(cn: str, key, issuer, issuer_key, ca: bool):
        b = (x509.CertificateBuilder().subject_name(subject(cn)).issuer_name(issuer)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(start).not_valid_after(end)
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if not ca:        # a name for rustls' certificate checks (not verified: see above)
            b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
        return b.sign(issuer_key, hashes.SHA256())

    out = Path(out)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = cert("v2x-mass run CA", ca_key, subject("v2x-mass run CA"), ca_key, True)
    _write_key(out / CA_KEY, ca_key)
    (out / CA_CERT).write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        _write_key(out / f"tls-{name}.key", key)
        (out / f"tls-{name}.pem").write_bytes(
            cert(name, key, ca.subject, ca_key, False).public_bytes(serialization.Encoding.PEM))


def zenoh_tls(config, material: TlsFiles | None, listen, connect, who: str) -> None:
    """Insert the TLS block into a zenoh.Config when any endpoint is tls/ (`who`: whose
    material it is, for the error)."""
    listen, connect = list(listen), list(connect)
    if not any(is_tls(e) for e in listen + connect):
        return
    if material is None:
        raise TlsError(f"tls/ endpoints need the run's TLS certificates for {who}: a keys folder "
                       "from `v2x-mass keys create` (--insecure runs have none)")
    tls = {"root_ca_certificate": str(material.ca), "enable_mtls": True,
           "verify_name_on_connect": False}
    if any(is_tls(e) for e in listen):
        tls.update(listen_private_key=str(material.key), listen_certificate=str(material.cert))
    if any(is_tls(e) for e in connect):
        tls.update(connect_private_key=str(material.key), connect_certificate=str(material.cert))
    config.insert_json5("transport/link/tls", json.dumps(tls))
