"""The retained `state` stays under its bound whatever the files and the links hold.

A dashboard drops a message over 256 KiB (`gateway.dashboard.fields.MAX_PAYLOAD_BYTES`):
a state that grew past it once the teaching file was large (every label was in it) left
every page showing the last state it took, `ready` and e-stop clear included. The
document is now fitted part by part (`gateway.service.state.BUDGETS`,
`gateway.service.bounded`). Here the whole gateway, on a real broker, with a teaching
file of 100 000 rows of the worst labels; generated documents, summaries and values:
tests/envelope/test_envelope_state.py.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from drivers.mqtt import MqttLink
from gateway.service.store import MAX_HEALTH_BYTES, StateStore, read_health
from gateway.shared.rig_values import GatewayState
from gateway.telemetry.publish import STATUS_CHARS, status_line
from tests.support.broker import Broker, Observer
from tests.support.gateway_harness import running_system
from tests.support.state_document import WORST_LABEL, teaching_file

RIG = "zdy4500lk-01"
# gateway.service.state.MAX_STATE_BYTES (tests/envelope/test_envelope_state.py)
MAX_STATE_BYTES = 128 * 1024
PAGE_LIMIT_BYTES = 256 * 1024  # what a dashboard takes in (gateway.dashboard.fields)


# -- end to end: a teaching file of 100 000 rows ----------------------------------------


@pytest.mark.timeout(120)
async def test_a_teaching_file_of_100000_long_labels_keeps_the_state_a_dashboard_takes(
    tmp_path: Path, broker: Broker
) -> None:
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    teaching_file(state_dir / "teach.csv", 100_000, WORST_LABEL)

    link = MqttLink(broker.mqtt_config(), RIG)
    with Observer(broker).connect(f"rodfeed/{RIG}/state") as observer:
        async with running_system(tmp_path, model=None, mqtt=link, wait_ready=False):

            def read(messages: list[Any]) -> bool:
                return any(b'"rows": 100000' in m.payload for m in messages)

            found = await observer.wait_for(read, 60.0, "a state that counts the rows")
    sizes = [len(m.payload) for m in found]
    assert max(sizes) <= MAX_STATE_BYTES < PAGE_LIMIT_BYTES, sizes
    last: dict[str, Any] = json.loads(found[-1].payload)
    state = last
    teaching = state["teaching"]
    assert teaching["rows"] == 100_000
    assert teaching["poses_truncated"] is True
    assert teaching["labels_truncated"] is True
    # The newest labels, whole and in file order: what a guide recovers its progress from.
    assert teaching["labels"][-1] == f"{WORST_LABEL[:59]}99999"
    numbers = [int(label[-5:]) for label in teaching["labels"]]
    assert numbers == list(range(100_000 - len(numbers), 100_000))
    assert state["state"] in ("ready", "degraded")


# -- the health file and STATUS=: the state's reasons, joined, bounded too -----------------


def test_a_reason_of_any_length_keeps_the_health_file_readable(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    store.prepare()
    reason = "model /var/lib/rodfeed/model.json: " + "é" * 400_000
    store.write_health("degraded", reason)
    assert store.health_path.stat().st_size <= MAX_HEALTH_BYTES
    health = read_health(store.health_path)
    assert health["state"] == "degraded"
    assert health["why"].startswith("model /var/lib/rodfeed/model.json: é")
    assert health["why"].endswith("…")


def test_a_reason_of_any_length_keeps_the_status_line_short() -> None:
    line = status_line(GatewayState.DEGRADED, ("x" * 100_000, "y"), "MQTT: down")
    assert len(line) == STATUS_CHARS
    assert line.startswith("rodfeed degraded: xxx")
    assert line.endswith("…")
    assert status_line(GatewayState.READY, ()) == "rodfeed ready"
