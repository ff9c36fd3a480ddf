"""The operator's login of `rodfeed dashboard`: sessions and CSRF tokens, on the
password hash and the limit on failed logins of `drivers.passwords` (one implementation
for every login of rodfeed; its names are kept importable from here). Pure: no I/O, the
clock is an argument.

A session is a random token (the cookie's value, HttpOnly, SameSite=Strict) that maps to
its own CSRF token, which every POST must carry in the ``X-CSRF-Token`` header; sessions
end after `SESSION_S` or on logout.
"""

from __future__ import annotations

import hmac
import secrets
from dataclasses import dataclass, field

from drivers.passwords import (
    DEFAULT_N,
    DEFAULT_P,
    DEFAULT_R,
    HASH_BYTES,
    MAX_CLIENTS,
    MAX_CONCURRENT_CHECKS,
    MAX_FAILURES,
    MAX_N,
    MAX_P,
    MAX_PASSWORD_BYTES,
    MAX_R,
    SALT_BYTES,
    SCHEME,
    WINDOW_S,
    LoginLimiter,
    PasswordHash,
    PasswordHashError,
    check_password,
    hash_password,
    parse_hash,
)

__all__ = [
    "DEFAULT_N",
    "DEFAULT_P",
    "DEFAULT_R",
    "HASH_BYTES",
    "MAX_CLIENTS",
    "MAX_CONCURRENT_CHECKS",
    "MAX_FAILURES",
    "MAX_N",
    "MAX_P",
    "MAX_PASSWORD_BYTES",
    "MAX_R",
    "MAX_SESSIONS",
    "SALT_BYTES",
    "SCHEME",
    "SESSION_S",
    "WINDOW_S",
    "LoginLimiter",
    "PasswordHash",
    "PasswordHashError",
    "Session",
    "Sessions",
    "check_password",
    "hash_password",
    "parse_hash",
]

SESSION_S = 8 * 3600.0
MAX_SESSIONS = 64


@dataclass
class Session:
    token: str
    csrf: str
    expires_s: float


@dataclass
class Sessions:
    """Logged-in operators: cookie token → session (with its CSRF token)."""

    lifetime_s: float = SESSION_S
    limit: int = MAX_SESSIONS
    _by_token: dict[str, Session] = field(default_factory=dict)

    def open(self, now_s: float) -> Session:
        self._expire(now_s)
        while len(self._by_token) >= self.limit:
            # The oldest goes first (dicts keep insertion order).
            self._by_token.pop(next(iter(self._by_token)))
        session = Session(
            secrets.token_urlsafe(32), secrets.token_urlsafe(32), now_s + self.lifetime_s
        )
        self._by_token[session.token] = session
        return session

    def get(self, token: str | None, now_s: float) -> Session | None:
        if not token:
            return None
        self._expire(now_s)
        # Looked up by the token itself; the token is 256 random bits, so a lookup that
        # fails early tells an attacker nothing worth the guess.
        return self._by_token.get(token)

    def valid_csrf(self, session: Session, offered: str | None) -> bool:
        return offered is not None and hmac.compare_digest(session.csrf, offered)

    def close(self, token: str | None) -> None:
        if token:
            self._by_token.pop(token, None)

    def _expire(self, now_s: float) -> None:
        for token in [t for t, s in self._by_token.items() if s.expires_s <= now_s]:
            del self._by_token[token]

    def __len__(self) -> int:
        return len(self._by_token)
