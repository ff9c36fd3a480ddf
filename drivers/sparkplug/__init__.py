"""A Sparkplug B 3.0 edge node (interfaces §15, docs/sparkplug.md): births, data by
exception and commands for SCADA hosts such as Ignition, over an MQTT session of its own.

Modules, pure first:

* `sparkplug_b.proto` — the specification's payload schema (Sparkplug 3.0, chapter 6).
* `sparkplug_b_pb2`   — generated from it by protoc (with its `.pyi` for the types); the
                        only module that knows the wire format. Never edited by hand.
* `topics`    — the topic namespace of one node, and the ids' rules.
* `payloads`  — `MetricSpec`, `NodeTable`; NBIRTH, NDATA and NDEATH made, NCMD read
                (writes or refusals, never an exception), ``seq`` and ``bdSeq``.
* `host`      — the primary host's STATE read (3.0 JSON) and followed (`HostWatch`).
* `edge`      — `SparkplugEdge`: the session (will, birth, data, rebirth, STATE, death).

Regenerating `sparkplug_b_pb2.py` and `.pyi` (only after a change to the schema):

    cd drivers/sparkplug
    python -m grpc_tools.protoc -I. --python_out=. --pyi_out=. sparkplug_b.proto

with grpcio-tools 1.74.0 (protoc 31.1, beside protobuf 6.31.1 in a venv of its own).
The generated module refuses a protobuf runtime older than the protoc that made it, so
that protoc is the one of rodfeed's lowest allowed protobuf (pyproject.toml: >=6.31.1):
a newer protoc would raise the lower bound with it.

Error tree (everything this package raises for the broker's sake derives from
`SparkplugError`; the edge keeps it as `last_error` instead of raising)::

    SparkplugError
    ├── SparkplugConfigError         a file of [sparkplug] cannot be used: the password
    │                                file, ca_file, cert_file, key_file (raised at
    │                                construction: exit 2, never retried)
    ├── SparkplugConnectError        could not connect (refused, unreachable, CONNACK
    │                                refused); `.tls_failure` when the TLS handshake did
    └── SparkplugConnectionLostError the session broke after connecting

`drivers.mqtt.transport`'s errors (and aiomqtt's under them) are translated in `edge`
with ``raise ... from``. This package's own names are those of the pure modules and the
errors: importing it loads no broker client (`edge` is imported by name, where a session
is wanted). A refused NCMD is data (`payloads.Refusal`), and a STATE that is
none is ignored; neither is an error. Arguments that cannot be encoded (a metric table
with two metrics of one name, a bad id) are `ValueError`.
"""

from __future__ import annotations

from drivers.sparkplug.errors import (
    SparkplugConfigError,
    SparkplugConnectError,
    SparkplugConnectionLostError,
    SparkplugError,
)
from drivers.sparkplug.payloads import (
    BDSEQ,
    REBIRTH,
    Datatype,
    MetricSpec,
    NodeTable,
    Refusal,
    Value,
    Write,
)

__all__ = [
    "BDSEQ",
    "REBIRTH",
    "Datatype",
    "MetricSpec",
    "NodeTable",
    "Refusal",
    "SparkplugConfigError",
    "SparkplugConnectError",
    "SparkplugConnectionLostError",
    "SparkplugError",
    "Value",
    "Write",
]
