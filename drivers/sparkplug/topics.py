"""The Sparkplug B topic namespace of one edge node (Sparkplug 3.0, chapter 4): pure.

``spBv1.0/<group_id>/<NBIRTH|NDEATH|NDATA|NCMD>/<edge_node_id>`` for the node, and
``spBv1.0/STATE/<host_id>`` for a host application's state. Every id is one topic level:
`check_id` refuses an empty one, one longer than 64 characters, and one holding ``/``,
``+``, ``#`` or a control character (the configuration refuses the same,
`config.links.sparkplug_id`; this is for ids that do not come from there).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

NAMESPACE = "spBv1.0"
_ID = re.compile(r"[^/+#\x00-\x1f\x7f]{1,64}")


def check_id(value: str, what: str) -> str:
    """`value` if it is one topic level; `ValueError` naming `what` otherwise."""
    if _ID.fullmatch(value) is None:
        raise ValueError(
            f"{what} {value!r} must be one MQTT topic level: 1 to 64 characters, none of "
            "them '/', '+', '#' or a control character"
        )
    return value


@dataclass(frozen=True)
class NodeTopics:
    """The topics of edge node `edge_node_id` in group `group_id`."""

    group_id: str
    edge_node_id: str

    def __post_init__(self) -> None:
        check_id(self.group_id, "group_id")
        check_id(self.edge_node_id, "edge_node_id")

    def _topic(self, message_type: str) -> str:
        return f"{NAMESPACE}/{self.group_id}/{message_type}/{self.edge_node_id}"

    @property
    def nbirth(self) -> str:
        return self._topic("NBIRTH")

    @property
    def ndeath(self) -> str:
        return self._topic("NDEATH")

    @property
    def ndata(self) -> str:
        return self._topic("NDATA")

    @property
    def ncmd(self) -> str:
        return self._topic("NCMD")


def state_topic(host_id: str) -> str:
    """Where host application `host_id` keeps its retained STATE (3.0)."""
    return f"{NAMESPACE}/STATE/{check_id(host_id, 'primary_host_id')}"
