"""An OPC UA server (asyncua) built from a generic description: objects, variables with
their engineering units and ranges, methods with their arguments. The driver knows
nothing of the rig; `gateway.telemetry.opcua` describes the rig to it.

Modules, pure first:

* `description` — what the server shows: `Variable`, `Method`, `Argument`, `Units`,
                  `Update` (a value and its `Quality`), `Call` and its `Answer` or
                  `Refusal`; checked by `check`, values fitted to their types.
* `access`      — who may do what: loopback or not, the security a host needs, the
                  users' logins (scrypt, bounded per address and in how many at once).
* `server`      — `OpcUaServer`, the edge to asyncua: the address space, the endpoints,
                  the sessions and their limits, the updates; the only module that
                  imports asyncua, and the one place where its and the socket's
                  exceptions are translated.

Error tree (``raise … from`` at the edge)::

    OpcUaError
    ├── OpcUaConfigError       a description or security settings the server cannot use:
    │   │                      paths twice, no segments; a non-loopback host without its
    │   │                      certificate, key, trusted clients or users
    │   └── OpcUaSecurityError cert_file, key_file or a trusted certificate unreadable,
    │                          not a certificate, not RSA, the key not the certificate's
    ├── OpcUaBindError         the address cannot be bound (in use, not ours): said by
    │                          the caller, who serves on without the server
    └── OpcUaServerError       asyncua failed while building or updating the address space

A refused method call is data (`description.Refusal`), never an exception; a client that
breaks the protocol is disconnected, never raised to the caller.
"""

from __future__ import annotations


class OpcUaError(Exception):
    """Everything this package raises."""


class OpcUaConfigError(OpcUaError):
    pass


class OpcUaSecurityError(OpcUaConfigError):
    pass


class OpcUaBindError(OpcUaError):
    pass


class OpcUaServerError(OpcUaError):
    pass


__all__ = [
    "OpcUaBindError",
    "OpcUaConfigError",
    "OpcUaError",
    "OpcUaSecurityError",
    "OpcUaServerError",
]
