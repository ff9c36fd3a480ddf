"""OPC UA in the tests: RSA certificates as an OPC UA application has them (Basic256Sha256
takes RSA keys; the URI in the subjectAltName is the application's), made at test time
with `cryptography`, and asyncua clients of every kind the server must tell apart.

    server = application_cert(tmp, "server", "urn:rodfeed:test")
    client = application_cert(tmp, "client", CLIENT_URI)
    async with secure_client(url, client, user="op", password="...") as c: ...

RSA-2048 keys take tens of milliseconds each; a module makes its few once.
"""

from __future__ import annotations

import contextlib
import datetime as dt
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

from asyncua import Client
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.ua import MessageSecurityMode
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CLIENT_URI = "urn:rodfeed:test-client"
_DAY = dt.timedelta(days=1)


@dataclass(frozen=True)
class AppCert:
    cert: Path
    key: Path
    uri: str


def application_cert(directory: Path, name: str, uri: str, *, expired: bool = False) -> AppCert:
    """A self-signed RSA-2048 application certificate and key (PEM) for `uri`."""
    directory.mkdir(parents=True, exist_ok=True)
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.UTC)
    start, end = (now - 10 * _DAY, now - _DAY) if expired else (now - _DAY, now + 30 * _DAY)
    certificate = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost")]
            ),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=True,
                key_encipherment=True,
                data_encipherment=True,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .sign(key, hashes.SHA256())
    )
    cert_path = directory / f"{name}.pem"
    key_path = directory / f"{name}-key.pem"
    cert_path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return AppCert(cert_path, key_path, uri)


@contextlib.asynccontextmanager
async def anonymous_client(url: str, timeout_s: float = 10.0) -> AsyncIterator[Client]:
    """An anonymous session over SecurityPolicy None."""
    client = Client(url, timeout=timeout_s)
    async with client:
        yield client


async def secure(client: Client, cert: AppCert) -> None:
    """Basic256Sha256 SignAndEncrypt with the client certificate `cert`."""
    client.application_uri = cert.uri
    await client.set_security(
        SecurityPolicyBasic256Sha256,
        str(cert.cert),
        str(cert.key),
        mode=MessageSecurityMode.SignAndEncrypt,
    )


@contextlib.asynccontextmanager
async def secure_client(
    url: str,
    cert: AppCert,
    *,
    user: str | None = None,
    password: str | None = None,
    timeout_s: float = 10.0,
) -> AsyncIterator[Client]:
    """A session over Basic256Sha256 SignAndEncrypt, as `user` when given."""
    client = Client(url, timeout=timeout_s)
    await secure(client, cert)
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    async with client:
        yield client
