"""The events that must survive chatter while the broker is away: the outbox's
priorities (drivers.mqtt.outbox) and the gateway's table of them
(gateway.publish.EVENT_PRIORITY).

* a flood of bus chatter through the gateway's publisher, the broker away: the feed and
  the emergency arrive once it is back (real Mosquitto):
  `test_chatter_never_evicts_feed_or_safety_events`;
* the outbox's order and bounds: `test_the_outbox_drops_the_lowest_priority_first`;
* every kind the gateway publishes has a priority:
  `test_every_event_kind_of_the_gateway_has_a_priority`.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json

from drivers.mqtt import outbox as mqtt_outbox
from drivers.mqtt.outbox import Message, Outbox
from drivers.systemd import Notifier
from gateway.telemetry import publish
from tests.support.broker import BrokerFactory, Observer
from tests.support.mqtt_links import BASE, make_link, wait_until
from tests.support.paths import ROOT


def test_the_outbox_drops_the_lowest_priority_first() -> None:
    def event(n: int, priority: mqtt_outbox.Priority) -> Message:
        return Message("event", "events", str(n).encode(), 1, False, priority=priority)

    outbox = Outbox(queue_size=4, event_buffer=5)
    outbox.put_event(event(1, mqtt_outbox.Priority.HIGH))
    outbox.put_event(event(2, mqtt_outbox.Priority.NORMAL))
    for n in range(3, 100):
        outbox.put_event(event(n, mqtt_outbox.Priority.LOW))
    held = [int(m.payload) for m in outbox.events()]
    assert held == [1, 2, 97, 98, 99]  # in order; chatter lost its oldest
    assert outbox.events_dropped == 94
    outbox.put_event(event(100, mqtt_outbox.Priority.HIGH))
    outbox.put_event(event(101, mqtt_outbox.Priority.NORMAL))
    outbox.put_event(event(102, mqtt_outbox.Priority.NORMAL))
    assert [int(m.payload) for m in outbox.events()] == [1, 2, 100, 101, 102]
    # Full of what matters: a new chatter event is the one that goes.
    outbox.put_event(event(103, mqtt_outbox.Priority.LOW))
    assert [int(m.payload) for m in outbox.events()] == [1, 2, 100, 101, 102]
    # Every NORMAL one goes before a HIGH; a buffer full of HIGH loses its oldest.
    for n in range(104, 110):
        outbox.put_event(event(n, mqtt_outbox.Priority.HIGH))
    assert [int(m.payload) for m in outbox.events()] == [105, 106, 107, 108, 109]
    # Out in order, and a failed publish goes back first.
    first = outbox.take()
    assert first is not None
    assert int(first.payload) == 105
    outbox.put_back(first)
    assert [int(m.payload) for m in iter(outbox.take, None)] == [105, 106, 107, 108, 109]
    assert len(outbox) == 0


def test_every_event_kind_of_the_gateway_has_a_priority() -> None:
    """The table covers every kind the gateway publishes (docs/mqtt.md's events)."""
    docs = (ROOT / "docs" / "mqtt.md").read_text()
    table = docs[docs.index("| kind | when") : docs.index("### `requested`")]
    kinds = {line.split("`")[1] for line in table.splitlines() if line.startswith("| `")}
    assert kinds <= set(publish.EVENT_PRIORITY), kinds - set(publish.EVENT_PRIORITY)
    feed = {"requested", "sent", "accepted", "placed", "refused", "abort"}
    safety = {"fault", "emergency", "emergency-flood", "two-senders"}
    assert all(publish.EVENT_PRIORITY[k] is mqtt_outbox.Priority.HIGH for k in feed)
    assert all(publish.EVENT_PRIORITY[k] > mqtt_outbox.Priority.LOW for k in safety)


async def test_chatter_never_evicts_feed_or_safety_events(broker_factory: BrokerFactory) -> None:
    """The gateway's publisher while the broker is away: a bound of 20 events, a feed and
    an emergency, then 500 events of bus chatter; what arrives once it is back."""
    b = broker_factory(persistence=True)
    events = f"{BASE}/events"

    Observer(b, client_id="dashboard", clean_session=False).connect(events, qos=1).close()
    async with make_link(b, event_buffer=20) as link:
        await wait_until(lambda: link.connected, what="connected")
        publisher = publish.Publisher(link, Notifier({}), lambda: dt.datetime.now(dt.UTC))
        b.stop()
        await wait_until(lambda: not link.connected, what="disconnected")
        publisher.event("requested", command="feed", sequence=1, rod=1, source="plc")
        publisher.event("emergency", sensor="angle", node=0x13, error_code=0x4210)
        for n in range(250):
            publisher.event("can-bus", state="warning" if n % 2 else "active", detail="")
            publisher.event("retransmission", sequence=1, answers=[0])
        publisher.event("placed", command="feed", sequence=1, rod=1, source="plc")
        assert link.events_dropped == 503 - 20
        b.start()
        await wait_until(lambda: link.connected and link.pending == 0, 10.0, "flushed")
        with Observer(b, client_id="dashboard", clean_session=False).connect() as back:
            await back.wait_topic(events, count=20)
            await asyncio.sleep(0.1)
            got = [json.loads(m.payload) for m in back.on(events)]
        kinds = [e["event"] for e in got]
        assert kinds[:2] == ["requested", "emergency"]
        assert kinds[-1] == "placed"
        assert len(kinds) == 20
        seqs = [e["seq"] for e in got]
        assert seqs == sorted(seqs)
