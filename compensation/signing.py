"""Ed25519 keys of the commissioning authority, which signs compensation models.

A checksum tells a damaged file from a whole one, not an edited one from the one
rodfeed wrote: anyone who can write the file can recompute it. A signature tells who
wrote it: the authority signs a model with its private key (`rodfeed sign-model`,
`rodfeed fit --sign-key`), the rig holds only the public key (`[compensation]
model_key_file`), so a rig PC that is taken over can read models but cannot sign one.
What is signed and how the signature is stored is the model file's business
(`compensation.model_file`); here are the keys, as PEM text:

    openssl genpkey -algorithm ed25519 -out model-signing.pem     # the authority's
    openssl pkey -in model-signing.pem -pubout -out model-key.pem  # the rig's

`SigningKey.from_pem` refuses a public key (signing needs the private one),
`VerifyKey.from_pem` refuses a private key (the rig must not hold it); both refuse a
key of another algorithm and an encrypted private key. A key's id is the start of the
SHA-256 of its raw public key: a model names the key it was signed with, so that a
model signed with another key is refused as such.

Pure: PEM bytes in, keys and signatures out (reading the key files is the caller's).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from compensation.errors import InputError

SCHEME = "ed25519"
# An Ed25519 key's PEM is ~120 bytes; far more is no key file of ours.
MAX_KEY_BYTES = 16 << 10
KEY_ID_HEX = 16
_GENERATE = "openssl genpkey -algorithm ed25519 -out KEY.pem"
_PUBLIC = "openssl pkey -in KEY.pem -pubout -out KEY.pub.pem"


class KeyFileError(InputError):
    """A key file that cannot be used as the key asked for; names the file."""


def key_id(public: Ed25519PublicKey) -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:KEY_ID_HEX]


def _is_private_pem(pem: bytes) -> bool:
    return b"PRIVATE KEY-----" in pem


def _is_public_pem(pem: bytes) -> bool:
    return b"-----BEGIN PUBLIC KEY-----" in pem


@dataclass(frozen=True)
class SigningKey:
    """The authority's private key."""

    private: Ed25519PrivateKey
    id: str

    @classmethod
    def from_pem(cls, pem: bytes, source: str = "key") -> SigningKey:
        if _is_public_pem(pem) and not _is_private_pem(pem):
            raise KeyFileError(
                f"{source}: a public key; signing needs the commissioning authority's "
                f"private key ({_GENERATE})"
            )
        try:
            key = serialization.load_pem_private_key(pem, password=None)
        except TypeError as exc:  # a password is needed
            raise KeyFileError(
                f"{source}: an encrypted private key; rodfeed takes an unencrypted one "
                "(keep it on the authority's machine, readable by its owner only)"
            ) from exc
        except (ValueError, UnsupportedAlgorithm) as exc:
            raise KeyFileError(f"{source}: not a PEM private key ({_GENERATE} makes one)") from exc
        if not isinstance(key, Ed25519PrivateKey):
            raise KeyFileError(f"{source}: not an Ed25519 key ({_GENERATE} makes one)")
        return cls(key, key_id(key.public_key()))

    def sign(self, message: bytes) -> bytes:
        return self.private.sign(message)


@dataclass(frozen=True)
class VerifyKey:
    """The public key a rig checks models with."""

    public: Ed25519PublicKey
    id: str

    @classmethod
    def from_pem(cls, pem: bytes, source: str = "key") -> VerifyKey:
        if _is_private_pem(pem):
            raise KeyFileError(
                f"{source}: a private key; the rig holds only the public key, so that it "
                f"cannot sign models itself ({_PUBLIC})"
            )
        try:
            key = serialization.load_pem_public_key(pem)
        except (ValueError, UnsupportedAlgorithm) as exc:
            raise KeyFileError(f"{source}: not a PEM public key ({_PUBLIC} makes one)") from exc
        if not isinstance(key, Ed25519PublicKey):
            raise KeyFileError(f"{source}: not an Ed25519 key ({_GENERATE} makes one)")
        return cls(key, key_id(key))

    def verifies(self, signature: bytes, message: bytes) -> bool:
        try:
            self.public.verify(signature, message)
        except InvalidSignature:
            return False
        return True
