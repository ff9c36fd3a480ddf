"""Passwords kept as salted scrypt hashes, and the limit on failed logins: the
dashboard's operator login and the OPC UA server's users. Pure: no I/O, the clock is an
argument.

The hash is a string of six fields separated by ``$``::

    scrypt$<n>$<r>$<p>$<salt, base64>$<hash, base64>

`hashlib.scrypt` with cost `n` (a power of two), block size `r` and parallelism `p`,
over the UTF-8 password and a random salt of `SALT_BYTES`, giving `HASH_BYTES`. The
defaults (n = 2¹⁴, r = 8, p = 1: 16 MiB, tens of ms) follow the scrypt paper's
interactive-login parameters. A check compares in constant time (`hmac.compare_digest`).
`rodfeed dashboard --hash-password` prints one.

Logins are limited per client address (`LoginLimiter`): each attempt is counted before
its password is hashed, as a failure until it proves right, so that `MAX_FAILURES`
attempts in `WINDOW_S` (at once or one after the other) are all an address gets before
it waits; the right password clears its address's count. Nothing else refuses a login:
no failures of other addresses lock out the operator (a global count of failures did:
six addresses with five guesses each refused the right password to everyone). What
bounds the work of many addresses together is the number of hashes computed at once
(`MAX_CONCURRENT_CHECKS`, each server's), and the connections a listener holds.

Errors: `PasswordHashError` (a ValueError), a hash string that cannot be used.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import secrets
from collections import deque
from dataclasses import dataclass, field

SCHEME = "scrypt"
SALT_BYTES = 16
HASH_BYTES = 32
DEFAULT_N, DEFAULT_R, DEFAULT_P = 2**14, 8, 1
# What a hash in a configuration may ask for: beyond, a check would take seconds and
# gigabytes (a hash is configuration, but a typo must not make a login a denial of service).
MAX_N, MAX_R, MAX_P = 2**20, 32, 16
MAX_PASSWORD_BYTES = 1024
MAX_FAILURES = 5
WINDOW_S = 60.0
MAX_CONCURRENT_CHECKS = 2
MAX_CLIENTS = 10_000


class PasswordHashError(ValueError):
    """A hash string that is not ``scrypt$n$r$p$salt$hash`` with usable parameters."""


@dataclass(frozen=True)
class PasswordHash:
    n: int
    r: int
    p: int
    salt: bytes
    digest: bytes

    def text(self) -> str:
        salt = base64.b64encode(self.salt).decode()
        digest = base64.b64encode(self.digest).decode()
        return f"{SCHEME}${self.n}${self.r}${self.p}${salt}${digest}"


def _memory_bytes(n: int, r: int) -> int:
    return 128 * n * r + 1024 * 1024


def _derive(password: str, salt: bytes, n: int, r: int, p: int, *, length: int) -> bytes:
    return hashlib.scrypt(
        password.encode("utf-8", "surrogatepass"),
        salt=salt,
        n=n,
        r=r,
        p=p,
        maxmem=_memory_bytes(n, r) * 2,
        dklen=length,
    )


def hash_password(
    password: str,
    *,
    n: int = DEFAULT_N,
    r: int = DEFAULT_R,
    p: int = DEFAULT_P,
    salt: bytes | None = None,
) -> str:
    """The configuration's string for `password`, with a fresh random salt."""
    if not password:
        raise ValueError("the password is empty")
    _check_parameters(n, r, p)
    salt = secrets.token_bytes(SALT_BYTES) if salt is None else salt
    digest = _derive(password, salt, n, r, p, length=HASH_BYTES)
    return PasswordHash(n, r, p, salt, digest).text()


def _check_parameters(n: int, r: int, p: int) -> None:
    if not (2 <= n <= MAX_N and n & (n - 1) == 0):
        raise PasswordHashError(f"scrypt n must be a power of two from 2 to {MAX_N}, not {n}")
    if not (1 <= r <= MAX_R and 1 <= p <= MAX_P):
        raise PasswordHashError(f"scrypt r must be 1 to {MAX_R} and p 1 to {MAX_P}")


def _b64(text: str, what: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise PasswordHashError(f"the {what} is not base64") from None


def parse_hash(text: str) -> PasswordHash:
    """The parts of a hash string; `PasswordHashError` saying what is wrong (never the
    string itself, which may be a password typed in the wrong place)."""
    parts = text.split("$")
    if len(parts) != 6 or parts[0] != SCHEME:
        raise PasswordHashError("not a hash of the form scrypt$n$r$p$salt$hash")
    try:
        n, r, p = (int(x) for x in parts[1:4])
    except ValueError:
        raise PasswordHashError("scrypt n, r and p must be whole numbers") from None
    _check_parameters(n, r, p)
    salt = _b64(parts[4], "salt")
    digest = _b64(parts[5], "hash")
    if len(salt) < 8 or not 16 <= len(digest) <= 128:
        raise PasswordHashError("the salt (at least 8 bytes) or the hash (16 to 128) is too short")
    return PasswordHash(n, r, p, salt, digest)


def check_password(password: str, stored: PasswordHash) -> bool:
    """Whether `password` gives `stored`; the comparison takes the same time either way."""
    if len(password.encode("utf-8", "surrogatepass")) > MAX_PASSWORD_BYTES:
        password = ""  # still derived, so that a long guess takes as long as a short one
    candidate = _derive(
        password, stored.salt, stored.n, stored.r, stored.p, length=len(stored.digest)
    )
    return hmac.compare_digest(candidate, stored.digest) and bool(password)


@dataclass
class LoginLimiter:
    """At most `per_client` login attempts per address in `window_s` seconds that did
    not prove right. `reserve` counts an attempt before its check; `succeeded` clears
    the address."""

    per_client: int = MAX_FAILURES
    window_s: float = WINDOW_S
    max_clients: int = MAX_CLIENTS
    _attempts: dict[str, deque[float]] = field(default_factory=dict)

    def _trim(self, client: str, now_s: float) -> deque[float] | None:
        mine = self._attempts.get(client)
        if mine is None:
            return None
        while mine and mine[0] <= now_s - self.window_s:
            mine.popleft()
        if not mine:
            del self._attempts[client]
            return None
        return mine

    def wait_s(self, client: str, now_s: float) -> float:
        """0 when `client` may try now, else the seconds until it may."""
        mine = self._trim(client, now_s)
        if mine is None or len(mine) < self.per_client:
            return 0.0
        return max(0.0, mine[0] + self.window_s - now_s)

    def reserve(self, client: str, now_s: float) -> float:
        """Count an attempt of `client` now, before its password is checked: 0 when it
        may go on, else the seconds to wait (and nothing counted)."""
        wait_s = self.wait_s(client, now_s)
        if wait_s > 0:
            return wait_s
        mine = self._attempts.get(client)
        if mine is None:
            while len(self._attempts) >= self.max_clients:
                # The address seen least recently goes (dicts keep insertion order, and an
                # address is put back at the end at each attempt).
                self._attempts.pop(next(iter(self._attempts)))
            mine = deque()
        else:
            del self._attempts[client]
        mine.append(now_s)
        self._attempts[client] = mine
        return 0.0

    def succeeded(self, client: str) -> None:
        self._attempts.pop(client, None)
