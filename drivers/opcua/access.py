"""Who may do what on the OPC UA server: pure rules, and the users' logins.

* **Loopback** (the server listens on 127.0.0.0/8, ``::1`` or ``localhost``): the endpoint
  SecurityPolicy None with anonymous sessions, which read, browse and subscribe, and may
  call only the methods marked `anonymous` (Abort: the MQTT rule, "abort is always
  accepted", holds here too). With a certificate and key, the Basic256Sha256
  SignAndEncrypt endpoint is offered beside it, for users.
* **Anywhere else**: only Basic256Sha256 SignAndEncrypt, no anonymous session. A
  `Security` for such a host without its certificate, key, trusted client certificates
  and users is refused (`OpcUaConfigError` naming what is missing).
* **A user's login** (a UserName token) is taken only on a Basic256Sha256 SignAndEncrypt
  channel whose client certificate is one of the trusted ones (pinned: the certificate
  itself, not an issuer), so a password never travels in clear, and only a holder of a
  trusted client key makes the server hash at all. Any other token (an X.509 user token,
  an issued token) is refused.
* **Nobody writes**: every variable is read-only, and the permission rules of `server`
  refuse the services that write or change the address space to every session.

`Logins` checks a user's password against its scrypt hash (`drivers.passwords`), in a
worker thread, at most `MAX_CONCURRENT_CHECKS` at once (a FIFO wait beyond), each
attempt counted per client address before its hash (`LoginLimiter`: 5 a minute, the
right password clears its address); an unknown user costs the same hash as a known one.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from config.links import loopback_host
from drivers.opcua import OpcUaConfigError
from drivers.passwords import (
    DEFAULT_N,
    DEFAULT_P,
    DEFAULT_R,
    MAX_CONCURRENT_CHECKS,
    LoginLimiter,
    PasswordHash,
    check_password,
)

# What an unknown user's password is checked against: the same work as a known user's,
# so that the time of a refusal does not tell which names exist.
_NOBODY = PasswordHash(DEFAULT_N, DEFAULT_R, DEFAULT_P, b"\x00" * 16, b"\x00" * 32)


def is_loopback(host: str) -> bool:
    """Whether a listen address reaches only this machine (`config.links.loopback_host`)."""
    return loopback_host(host)


@dataclass(frozen=True)
class Security:
    """What the server's endpoints take. Build it with `for_host`."""

    anonymous: bool
    cert_file: Path | None = None
    key_file: Path | None = None
    trusted_certs: tuple[Path, ...] = ()  # files, or directories of .pem/.der files
    users: Mapping[str, PasswordHash] = field(default_factory=dict)

    @property
    def encrypted(self) -> bool:
        """Whether the Basic256Sha256 SignAndEncrypt endpoint is offered."""
        return self.cert_file is not None

    @classmethod
    def for_host(
        cls,
        host: str,
        *,
        cert_file: Path | None = None,
        key_file: Path | None = None,
        trusted_certs: tuple[Path, ...] = (),
        users: Mapping[str, PasswordHash] | None = None,
        keys: Mapping[str, str] | None = None,
    ) -> Security:
        """The rules above for `host`; `keys` names each setting in errors (the
        configuration's key for "cert_file", "key_file", "trusted_certs", "users")."""
        users = dict(users or {})
        name = {k: k for k in ("cert_file", "key_file", "trusted_certs", "users")}
        name.update(keys or {})
        if (cert_file is None) != (key_file is None):
            raise OpcUaConfigError(
                f"{name['cert_file']} and {name['key_file']} go together: give both or neither"
            )
        loopback = is_loopback(host)
        if not loopback:
            given = {
                "cert_file": cert_file,
                "key_file": key_file,
                "trusted_certs": trusted_certs,
                "users": users,
            }
            missing = [name[k] for k, v in given.items() if not v]
            if missing:
                raise OpcUaConfigError(
                    f"host {host!r} is not loopback: the server then takes only "
                    f"Basic256Sha256 SignAndEncrypt with trusted client certificates and "
                    f"users, and needs {', '.join(missing)}"
                )
        if (users or trusted_certs) and cert_file is None:
            raise OpcUaConfigError(
                f"{name['users']} and {name['trusted_certs']} need {name['cert_file']} and "
                f"{name['key_file']}: a login is taken only on an encrypted channel"
            )
        return cls(loopback, cert_file, key_file, tuple(trusted_certs), users)


class Token(StrEnum):
    ANONYMOUS = "anonymous"
    USERNAME = "username"
    OTHER = "other"


def admit(security: Security, token: Token, *, encrypted: bool, trusted: bool) -> str | None:
    """The StatusCode name that refuses a session's activation, or None to go on (an
    anonymous session is then admitted; a user's password is then checked)."""
    if token is Token.ANONYMOUS:
        return None if security.anonymous else "BadIdentityTokenRejected"
    if token is Token.OTHER or not security.users:
        return "BadIdentityTokenRejected"
    if not encrypted:
        # A password over an unencrypted channel (SecurityPolicy None) would be readable.
        return "BadSecurityModeInsufficient"
    if not trusted:
        return "BadCertificateUntrusted"
    return None


@dataclass
class Logins:
    """The users' passwords, checked off the event loop and bounded (module docstring)."""

    users: Mapping[str, PasswordHash]
    limiter: LoginLimiter = field(default_factory=LoginLimiter)
    clock: Callable[[], float] = time.monotonic
    max_concurrent: int = MAX_CONCURRENT_CHECKS
    check: Callable[[str, PasswordHash], bool] = check_password
    _slots: asyncio.Semaphore | None = None

    async def verify(self, address: str, name: str, password: str) -> bool:
        """Whether `name` logs in with `password` from `address` now; False without a
        hash when the address has used its attempts."""
        if self.limiter.reserve(address, self.clock()) > 0:
            return False
        if self._slots is None:
            self._slots = asyncio.Semaphore(self.max_concurrent)
        stored = self.users.get(name)
        async with self._slots:
            good = await asyncio.to_thread(self.check, password, stored or _NOBODY)
        if good and stored is not None:
            self.limiter.succeeded(address)
            return True
        return False
