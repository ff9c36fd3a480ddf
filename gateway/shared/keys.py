"""The keys that sign models (`compensation.signing`), read from their PEM files with
their modes checked."""

from __future__ import annotations

from pathlib import Path

from compensation.signing import MAX_KEY_BYTES, SigningKey, VerifyKey
from config.schema import RodfeedConfig
from drivers.files import FileStoreError, read_file
from gateway.shared.inputs import BadInputError


def _read_key(path: Path, what: str) -> tuple[bytes, int]:
    try:
        data, info = read_file(path, max_bytes=MAX_KEY_BYTES, regular_only=True)
    except FileStoreError as exc:
        raise BadInputError(f"{what}: {exc}") from exc
    return data, info.st_mode


def read_signing_key(path: Path) -> SigningKey:
    """The authority's private key from a PEM file that only its owner can read."""
    data, mode = _read_key(path, "--key")
    key = SigningKey.from_pem(data, str(path))
    if mode & 0o077:
        raise BadInputError(
            f"{path}: a private key that others than its owner can read or write (mode "
            f"{mode & 0o777:04o}); make it private: chmod 600 {path}"
        )
    return key


def read_verify_key(path: Path) -> VerifyKey:
    """The public key of `[compensation] model_key_file`, from a PEM file that not
    everyone can replace."""
    data, mode = _read_key(path, "compensation.model_key_file")
    key = VerifyKey.from_pem(data, str(path))
    if mode & 0o002:
        raise BadInputError(
            f"{path}: anyone can write this key file (mode {mode & 0o777:04o}), and with it "
            f"sign models; chmod o-w {path}"
        )
    return key


def verify_key(config: RodfeedConfig) -> VerifyKey | None:
    """The key models must be signed with (None: `model_key_file` is not set)."""
    name = config.compensation.model_key_file
    return read_verify_key(Path(name)) if name else None
