"""Which Host and Origin the dashboard answers (pure): `[dashboard] allowed_hosts`.

A page on another site cannot read the dashboard (no CORS), unless it makes its own
name point at the dashboard's address (DNS rebinding): the browser then sees one origin,
and the page reads `/events` and posts logins as if it were the dashboard's own. What
it cannot change is the name in the request's Host header, its own: so every request
whose Host is not one of the dashboard's names is refused, and every POST must carry the
Origin of a page served under one of them (the browser sets Origin on every POST and a
page cannot forge it).

With `allowed_hosts` empty, the names are what make sense for `[dashboard] host`:

* a loopback address or ``localhost``: ``localhost``, ``127.0.0.1``, ``::1``;
* one address or name: it, and those of loopback;
* every interface (``0.0.0.0``, ``::``, empty): any IP address typed as one (a page
  cannot rebind an address, only a name), ``localhost`` and this machine's host name.

A name the browsers use (the control room's DNS name of the machine) must be listed.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from urllib.parse import urlsplit

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
EVERY_INTERFACE = frozenset({"", "0.0.0.0", "::"})


def _is_address(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def normal(name: str) -> str:
    """A host as compared: lower case, no final dot, an IPv6 address in its short form."""
    name = name.strip().lower().rstrip(".")
    if name.startswith("[") and name.endswith("]"):
        name = name[1:-1]
    if ":" in name:
        try:
            return str(ipaddress.IPv6Address(name))
        except ValueError:
            return name
    return name


def host_of(header: str | None) -> str | None:
    """The host of a Host header (``name``, ``name:port``, ``[v6]:port``), normalised;
    None when there is none or it is not one."""
    if not header or len(header) > 300 or any(c in header for c in "/@?#\\ \t\r\n\x00"):
        return None
    text = header.strip()
    if text.startswith("["):
        end = text.find("]")
        if end < 0 or (text[end + 1 :] and not _is_port(text[end + 1 :])):
            return None
        return normal(text[: end + 1])
    if text.count(":") == 1:
        name, port = text.split(":")
        if not port.isdigit():
            return None
        text = name
    elif ":" in text:
        return None  # an IPv6 address must be bracketed in a Host header
    return normal(text) or None


def _is_port(text: str) -> bool:
    return text.startswith(":") and text[1:].isdigit()


@dataclass(frozen=True)
class HostPolicy:
    names: frozenset[str]
    any_address: bool = False

    def allows(self, host: str | None) -> bool:
        if host is None:
            return False
        return host in self.names or (self.any_address and _is_address(host))

    def described(self) -> str:
        listed = ", ".join(sorted(self.names))
        return f"{listed} or any IP address" if self.any_address else listed


def policy_for(listen_host: str, allowed: tuple[str, ...], machine_name: str) -> HostPolicy:
    """The names the dashboard answers to (see the module docstring)."""
    if allowed:
        return HostPolicy(frozenset(normal(n) for n in allowed))
    host = normal(listen_host)
    if host in EVERY_INTERFACE:
        names = {*LOOPBACK_NAMES, normal(machine_name)} - {""}
        return HostPolicy(frozenset(names), any_address=True)
    return HostPolicy(frozenset({*LOOPBACK_NAMES, host}))


def same_origin(origin: str | None, host_header: str | None, secure: bool) -> bool:
    """Whether a request's Origin is the page's own: scheme, host and port of the
    request itself (its Host header, already allowed)."""
    if not origin or not host_header or origin == "null" or len(origin) > 300:
        return False
    try:
        parts = urlsplit(origin)
        port = parts.port
    except ValueError:
        return False
    scheme = "https" if secure else "http"
    if parts.scheme != scheme or parts.path or parts.query or parts.username or not parts.hostname:
        return False
    default = 443 if secure else 80
    mine = host_of(host_header)
    header_port = _header_port(host_header)
    return normal(parts.hostname) == mine and (port or default) == (header_port or default)


def _header_port(header: str) -> int | None:
    text = header.strip()
    tail = text[text.find("]") + 1 :] if text.startswith("[") else text
    if ":" in tail:
        port = tail.rsplit(":", 1)[1]
        return int(port) if port.isdigit() else None
    return None
