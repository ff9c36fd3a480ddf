"""The recorded stream of one rig that the fleet replays (tests/support/fleet.py): what a
real gateway published on MQTT in a few seconds, as it came.

`tests/fixtures/fleet/stream.jsonl` was made by `record` (re-record it with
``.venv/bin/python -m tests.support.fleet_stream``): the whole gateway of the end-to-end
tests (tests/support/gateway_harness.py: the simulated rig on a virtual CAN bus, the fake
EFORT robot, a paper model fitted on the shipped rig) with its own MQTT link
(`drivers.mqtt.MqttLink`) to a real Mosquitto, at the shipped `[service]` periods (state
every second, sensors at 10 Hz), while the rig holds, is fed one rod (the four feed
events, the target, the state's last feed) and moves on. A paho client subscribed to
``rodfeed/<rig>/#`` (MQTT 5, "retain as published", QoS 2: each message's own flags)
wrote one JSON line per message::

    {"at_s": 0.412, "topic": "sensors", "retain": false, "qos": 0, "payload": "{…}"}

`at_s` is when it came, from the first message; `topic` the part after
``rodfeed/<rig>/``; `payload` the text exactly as published. The gateway's Home
Assistant configs (``homeassistant/…``) are not in it: no dashboard reads them.

`load` reads it back as `Recorded` messages; `check` says what is wrong with a stream
that could not be replayed as the gateway's (the test of the fixture calls it).
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.support.paths import FIXTURES

STREAM = FIXTURES / "fleet" / "stream.jsonl"
RECORDED_RIG = "zdy4500lk-01"
TOPICS = frozenset({"status", "state", "sensors", "events", "target"})


@dataclass(frozen=True)
class Recorded:
    """One message of the recording."""

    at_s: float
    topic: str
    retain: bool
    qos: int
    payload: bytes

    def body(self) -> Any:
        return json.loads(self.payload)


def load(path: Path = STREAM) -> tuple[Recorded, ...]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            row = json.loads(line)
            out.append(
                Recorded(
                    float(row["at_s"]),
                    str(row["topic"]),
                    bool(row["retain"]),
                    int(row["qos"]),
                    str(row["payload"]).encode(),
                )
            )
    return tuple(out)


def check(stream: tuple[Recorded, ...]) -> list[str]:
    """What keeps `stream` from being a gateway's own: empty when it is one."""
    problems = []
    kinds = {m.topic for m in stream}
    for needed in ("status", "state", "sensors", "events"):
        if needed not in kinds:
            problems.append(f"no {needed} message")
    if kinds - TOPICS:
        problems.append(f"topics no gateway publishes: {sorted(kinds - TOPICS)}")
    if any(b.at_s < a.at_s for a, b in itertools.pairwise(stream)):
        problems.append("messages out of time order")
    for m in stream:
        if m.topic == "status":
            continue
        body = m.body()
        if not isinstance(body, dict) or not isinstance(body.get("time"), str):
            problems.append(f"a {m.topic} message without its time")
    events = [m.body() for m in stream if m.topic == "events"]
    seqs = [e.get("seq") for e in events]
    if seqs != list(range(seqs[0], seqs[0] + len(seqs))) if seqs else False:
        problems.append(f"events' seq not one by one: {seqs}")
    return problems


# -- recording -------------------------------------------------------------------------


class _Tap:
    """A paho client (its own thread) that writes down every message with its time."""

    def __init__(self, host: str, port: int, topic: str) -> None:
        import paho.mqtt.client as paho  # noqa: PLC0415 - only the recording needs it
        from paho.mqtt.enums import CallbackAPIVersion  # noqa: PLC0415
        from paho.mqtt.subscribeoptions import SubscribeOptions  # noqa: PLC0415

        self.rows: list[tuple[float, str, bool, int, bytes]] = []
        self._lock = threading.Lock()
        self._subscribed = threading.Event()
        self._client = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv5)
        self._client.on_message = self._on_message
        self._client.on_subscribe = lambda *_: self._subscribed.set()
        self._client.on_connect = lambda client, *_: client.subscribe(
            topic, options=SubscribeOptions(qos=2, retainAsPublished=True)
        )
        self._client.connect(host, port)
        self._client.loop_start()
        if not self._subscribed.wait(5):
            raise TimeoutError("the recorder did not subscribe")

    def _on_message(self, _client: Any, _userdata: Any, message: Any) -> None:
        row = (time.monotonic(), message.topic, bool(message.retain), message.qos, message.payload)
        with self._lock:
            self.rows.append(row)

    def close(self) -> list[tuple[float, str, bool, int, bytes]]:
        self._client.disconnect()
        self._client.loop_stop()
        with self._lock:
            return list(self.rows)


async def record(out: Path = STREAM, seconds: float = 5.0) -> int:
    """Record a real gateway's MQTT output for `seconds` into `out`; the message count."""
    # What the recording runs: imported here, so a test that only loads the stream
    # imports no gateway.
    from compensation.teaching import format_teaching_csv  # noqa: PLC0415
    from drivers.mqtt import MqttLink  # noqa: PLC0415
    from drivers.sim.motion import Hold, Motion, MoveTo  # noqa: PLC0415
    from gateway.shared.fitting import fit  # noqa: PLC0415
    from tests.support.broker import Broker  # noqa: PLC0415
    from tests.support.gateway_harness import FEED_AT, running_system  # noqa: PLC0415
    from tests.support.rig import make_teaching, rigid_error, shipped_rig  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        config, chain, grid = shipped_rig()
        teach, model = root / "teach.csv", root / "model.json"
        teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
        fit(config, teach, model, "paper")
        broker = Broker(root / "broker")
        broker.start()
        try:
            tap = _Tap(broker.host, broker.port, f"rodfeed/{RECORDED_RIG}/#")
            # Held for the feed, then a move across the sector: sensors that change.
            motion = Motion(FEED_AT, [Hold(2.5), MoveTo(2.0, 160.0, 130.0, 26.0), Hold(3600.0)])
            link = MqttLink(broker.mqtt_config(), RECORDED_RIG)
            (root / "gateway").mkdir()
            started = time.monotonic()
            async with running_system(
                root / "gateway", model=model, mqtt=link, motion=motion, state_period_ms=1000.0
            ) as system:
                await asyncio.sleep(max(0.0, 1.0 - (time.monotonic() - started)))
                await system.feed(rod=7)
                await asyncio.sleep(max(0.0, seconds - (time.monotonic() - started)))
                rows = tap.close()
        finally:
            broker.kill()
    prefix = f"rodfeed/{RECORDED_RIG}/"
    rows = [r for r in rows if r[1].startswith(prefix) and "/cmd/" not in r[1]]
    first = rows[0][0]
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", encoding="utf-8") as file:
        for at, topic, retain, qos, payload in rows:
            row = {
                "at_s": round(at - first, 3),
                "topic": topic.removeprefix(prefix),
                "retain": retain,
                "qos": qos,
                "payload": payload.decode(),
            }
            file.write(json.dumps(row, ensure_ascii=False) + "\n")
    return len(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description="re-record the fleet's stream of one rig")
    parser.add_argument("--out", type=Path, default=STREAM)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    count = asyncio.run(record(args.out, args.seconds))
    problems = check(load(args.out))
    print(json.dumps({"out": str(args.out), "messages": count, "problems": problems}))


if __name__ == "__main__":
    main()
