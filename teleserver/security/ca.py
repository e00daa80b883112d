"""A small certificate authority for one deployment (`cryptography`): a self-signed CA and the leaf certificates
Zenoh's TLS links use, one per identity.

Keys are ECDSA P-256 (rustls, Zenoh's TLS stack, accepts them; small and fast to make). A leaf's common name (CN)
is the identity's name: with mutual TLS, Zenoh's access control matches it (`cert_common_names`). A leaf that
accepts connections (the router) also needs subject alternative names that the connecting side dials (DNS names
such as `localhost` or the router's host name, IP addresses such as 127.0.0.1): rustls checks those, not the CN.
Files are PEM; private keys are written with mode 0600 and unencrypted (Zenoh reads plain PEM keys).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

MAX_VALIDITY_DAYS = 3650


@dataclass(frozen=True)
class CertSpec:
    """One leaf certificate. common_name: the identity (Zenoh ACL `cert_common_names`); dns_names / ip_addresses:
    the names a peer may dial this one by (only needed on the accepting side); validity_days in [1, 3650]."""

    common_name: str
    dns_names: tuple[str, ...] = ()
    ip_addresses: tuple[str, ...] = ()
    validity_days: int = 825

    def __post_init__(self) -> None:
        if not self.common_name or len(self.common_name) > 64:
            raise ValueError(f"common_name must be 1..64 characters, got {self.common_name!r}")
        if not 1 <= self.validity_days <= MAX_VALIDITY_DAYS:
            raise ValueError(f"validity_days must be in [1, {MAX_VALIDITY_DAYS}], got {self.validity_days}")
        for ip in self.ip_addresses:
            try:
                ipaddress.ip_address(ip)
            except ValueError:
                raise ValueError(f"ip_addresses: {ip!r} is not an IP address (host names go in dns_names)") from None
        for name in self.dns_names:
            if not name or " " in name or "/" in name:
                raise ValueError(f"dns_names: {name!r} is not a host name")


@dataclass(frozen=True)
class IssuedCert:
    """Paths of one issued certificate and its private key (PEM)."""

    common_name: str
    certificate: Path
    private_key: Path


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # never world-readable, even briefly
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o600)  # also when the file already existed
        f.write(data)


def _name(cn: str, org: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, org), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


class CertificateAuthority:
    """A CA kept as two PEM files (`ca.pem`, `ca.key`). `create` makes a new one, `load` reads one back,
    `issue` signs a leaf for a CertSpec and writes `<cn>.pem` / `<cn>.key` into a folder."""

    def __init__(self, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey, cert_path: Path) -> None:
        self.cert = cert
        self.key = key
        self.cert_path = cert_path

    @classmethod
    def create(cls, folder: Path, name: str = "haptic-act deployment CA", validity_days: int = 3650,
               organization: str = "haptic-act") -> "CertificateAuthority":
        if not 1 <= validity_days <= MAX_VALIDITY_DAYS:
            raise ValueError(f"validity_days must be in [1, {MAX_VALIDITY_DAYS}], got {validity_days}")
        folder = Path(folder)
        key = _new_key()
        now = dt.datetime.now(dt.timezone.utc)
        subject = _name(name, organization)
        cert = (
            x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))  # tolerate small clock skew between machines
            .not_valid_after(now + dt.timedelta(days=validity_days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False),
                           critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256())
        )
        folder.mkdir(parents=True, exist_ok=True)
        cert_path = folder / "ca.pem"
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(key, folder / "ca.key")
        return cls(cert, key, cert_path)

    @classmethod
    def load(cls, folder: Path) -> "CertificateAuthority":
        folder = Path(folder)
        cert_path, key_path = folder / "ca.pem", folder / "ca.key"
        if not cert_path.is_file() or not key_path.is_file():
            raise FileNotFoundError(f"no CA in {folder} (expected ca.pem and ca.key; `teleserver certs init` makes one)")
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{key_path}: expected an EC private key")
        return cls(cert, key, cert_path)

    def issue(self, spec: CertSpec, folder: Path) -> IssuedCert:
        """Sign a leaf for `spec`; usable both to accept (server auth) and to dial (client auth) TLS links."""
        folder = Path(folder)
        key = _new_key()
        now = dt.datetime.now(dt.timezone.utc)
        not_after = min(now + dt.timedelta(days=spec.validity_days), self.cert.not_valid_after_utc)
        sans: list[x509.GeneralName] = [x509.DNSName(n) for n in spec.dns_names]
        sans += [x509.IPAddress(ipaddress.ip_address(ip)) for ip in spec.ip_addresses]
        builder = (
            x509.CertificateBuilder().subject_name(_name(spec.common_name, "haptic-act"))
            .issuer_name(self.cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
        )
        if sans:
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = builder.sign(self.key, hashes.SHA256())
        folder.mkdir(parents=True, exist_ok=True)
        cert_path, key_path = folder / f"{spec.common_name}.pem", folder / f"{spec.common_name}.key"
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(key, key_path)
        return IssuedCert(spec.common_name, cert_path, key_path)


def common_name(cert_path: Path) -> str:
    """The CN of a PEM certificate file."""
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""
