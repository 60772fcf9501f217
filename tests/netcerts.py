"""Throwaway certificates for the TLS tests (``cryptography``): a CA, leaf certificates it signs.

``make_pki(dir)`` writes a test CA and two leaves signed by it (``server``, ``client``) and a
second, rogue CA with a leaf of its own (``rogue``). Every leaf is valid for both sides of a
TLS link (serverAuth and clientAuth) and names ``localhost`` and ``127.0.0.1`` in its
subjectAltName: rustls (Zenoh's TLS) checks the name of the endpoint it connects to against
the SAN, and a ``tls/127.0.0.1:PORT`` endpoint needs the IP entry. EC P-256 keys (fast to
make); the private keys are written in PKCS#8 PEM, the form rustls reads.
"""
from __future__ import annotations

import datetime as _dt
import ipaddress
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

__all__ = ["Leaf", "PKI", "make_ca", "make_leaf", "make_pki"]


@dataclass(frozen=True)
class Leaf:
    """A certificate and its key, as PEM files, with the CA file that signed it."""

    cert: str
    key: str
    ca: str
    common_name: str


@dataclass(frozen=True)
class PKI:
    ca: str          # the test CA's certificate (PEM)
    server: Leaf     # signed by the test CA
    client: Leaf     # signed by the test CA
    rogue_ca: str    # a second CA nobody trusts
    rogue: Leaf      # signed by the rogue CA


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(key, path: Path, password: Optional[bytes] = None) -> None:
    from cryptography.hazmat.primitives import serialization
    enc = (serialization.BestAvailableEncryption(password) if password
           else serialization.NoEncryption())
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, enc))


def _write_cert(cert, path: Path) -> None:
    from cryptography.hazmat.primitives import serialization
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(directory: Path, name: str) -> tuple[str, object, object]:
    """A self-signed CA: (certificate file, certificate, key). Valid from an hour ago for a day."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _dt.datetime.now(_dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(hours=1)).not_valid_after(now + _dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    path = Path(directory) / f"{name}.pem"
    _write_cert(cert, path)
    return str(path), cert, key


def make_leaf(directory: Path, name: str, ca_file: str, ca_cert, ca_key, *,
              dns: Sequence[str] = ("localhost",), ips: Sequence[str] = ("127.0.0.1",),
              common_name: Optional[str] = None, expired: bool = False,
              password: Optional[bytes] = None) -> Leaf:
    """A leaf certificate signed by ``ca_cert``/``ca_key`` for both TLS sides, its SAN ``dns`` + ``ips``
    (none: no SAN extension); ``expired``: valid for an hour that ended an hour ago; ``password``:
    the key file encrypted with it."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _key()
    cn = common_name or name
    now = _dt.datetime.now(_dt.timezone.utc) - _dt.timedelta(hours=2 if expired else 0)
    life = _dt.timedelta(hours=2) if expired else _dt.timedelta(days=1)
    san = [x509.DNSName(d) for d in dns] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - _dt.timedelta(hours=1)).not_valid_after(now - _dt.timedelta(hours=1) + life)
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                     ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                              critical=False))
    if san:
        builder = builder.add_extension(x509.SubjectAlternativeName(san), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    cert_path, key_path = Path(directory) / f"{name}.crt", Path(directory) / f"{name}.key"
    _write_cert(cert, cert_path)
    _write_key(key, key_path, password)
    return Leaf(str(cert_path), str(key_path), ca_file, cn)


def make_pki(directory: Path) -> PKI:
    """The test CA with ``server`` and ``client`` leaves, and a rogue CA with its ``rogue`` leaf."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    ca_file, ca_cert, ca_key = make_ca(directory, "test-ca")
    rogue_file, rogue_cert, rogue_key = make_ca(directory, "rogue-ca")
    return PKI(ca=ca_file,
               server=make_leaf(directory, "server", ca_file, ca_cert, ca_key),
               client=make_leaf(directory, "client", ca_file, ca_cert, ca_key),
               rogue_ca=rogue_file,
               rogue=make_leaf(directory, "rogue", rogue_file, rogue_cert, rogue_key))
