"""`drivers.mqtt.MqttLink` against a real Mosquitto broker (see `tests/support/broker.py`).

The observer is a plain paho client on its own thread; each test runs in an event loop
of its own (pytest-asyncio), and every wait is bounded.
"""

from __future__ import annotations

import asyncio
import json
import random
import ssl
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import pytest

from drivers.mqtt import (
    Command,
    MqttConnectError,
    MqttLink,
    backoff_delay_s,
)
from drivers.mqtt.commands import (
    AbortFields,
    MotionFields,
    ReloadFields,
    TeachFields,
    ZeroFields,
)
from tests.support import broker as broker_module
from tests.support import deadline
from tests.support.broker import (
    Broker,
    BrokerFactory,
    Observer,
    Received,
)
from tests.support.mqtt_links import BASE, RIG, make_link, wait_until
from tests.support.paths import ROOT

# teach, zero, refit and reload are refused unless the configuration enables them.
COMMISSIONING = {"allow_commissioning_commands": True}
STATUS = f"{BASE}/status"


# Each test of one link on loopback within the link's deadline.
pytestmark = pytest.mark.timeout(deadline.LINK_DEADLINE_S)


async def next_command(link: MqttLink, timeout_s: float = 5.0) -> Command:
    async with asyncio.timeout(timeout_s):
        async for command in link.commands():
            return command
    raise AssertionError("commands() ended")


def last_is(text: str) -> Callable[[list[Received]], bool]:
    return lambda messages: [m.text() for m in messages][-1:] == [text]


class FixedRandom(random.Random):
    """random() always returns `value`: takes the jitter out to see the growth."""

    def __init__(self, value: float) -> None:
        super().__init__(0)
        self.value = value

    def random(self) -> float:
        return self.value


# -- status: online, offline, last will --------------------------------------------------


async def test_online_is_retained_on_connect_and_telemetry_flows(broker: Broker) -> None:
    async with make_link(broker) as link:
        await wait_until(lambda: link.connected, what="connected")
        # Subscribing only now: a late dashboard must see `online`, i.e. it is retained.
        with Observer(broker).connect(STATUS, f"{BASE}/sensors") as obs:
            status = await obs.wait_topic(STATUS)
            assert [(m.text(), m.retain) for m in status] == [("online", True)]
            link.publish("sensors", {"h": 1.5})
            sensors = await obs.wait_topic(f"{BASE}/sensors")
            assert json.loads(sensors[0].payload) == {"h": 1.5}
            assert not sensors[0].retain
        assert link.published >= 2
        assert link.last_error is None


async def test_clean_close_publishes_retained_offline(broker: Broker) -> None:
    with Observer(broker).connect(STATUS) as obs:
        link = make_link(broker)
        async with link:
            await obs.wait_for(lambda ms: any(m.text() == "online" for m in ms), what="on")
        assert not link.connected
        await obs.wait_for(last_is("offline"), what="offline")
    with Observer(broker).connect(STATUS) as late:
        status = await late.wait_topic(STATUS)
        assert [(m.text(), m.retain) for m in status] == [("offline", True)]
    await link.close()  # idempotent
    async with asyncio.timeout(1):
        assert [c async for c in link.commands()] == []  # ends once closed


LINK_SCRIPT = """
import asyncio, sys
from config.links import MqttConfig
from drivers.mqtt import MqttLink

async def main() -> None:
    config = MqttConfig(enabled=True, host="127.0.0.1", port=int(sys.argv[1]))
    async with MqttLink(config, sys.argv[2], keepalive_s=60) as link:
        while not link.connected:
            await asyncio.sleep(0.01)
        print("connected", flush=True)
        await asyncio.sleep(60)

asyncio.run(main())
"""


async def test_last_will_is_retained_offline_when_the_process_is_killed(broker: Broker) -> None:
    with Observer(broker).connect(STATUS) as obs:
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            LINK_SCRIPT,
            str(broker.port),
            RIG,
            cwd=ROOT,
            stdout=subprocess.PIPE,
        )
        try:
            assert proc.stdout is not None
            async with asyncio.timeout(10):
                line = await proc.stdout.readline()
            assert line.strip() == b"connected"
            await obs.wait_for(last_is("online"))
            proc.kill()  # SIGKILL: no clean disconnect, no `offline` of its own
            async with asyncio.timeout(5):
                await proc.wait()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        await obs.wait_for(last_is("offline"), what="last will")
        assert [m.text() for m in obs.on(STATUS)][-2:] == ["online", "offline"]
    with Observer(broker).connect(STATUS) as late:
        status = await late.wait_topic(STATUS)
        assert [(m.text(), m.retain) for m in status] == [("offline", True)]


async def test_cancelling_run_still_says_offline_and_propagates(broker: Broker) -> None:
    with Observer(broker).connect(STATUS) as obs:
        link = make_link(broker)
        task = asyncio.create_task(link.run())
        await wait_until(lambda: link.connected, what="connected")
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        await obs.wait_for(last_is("offline"), what="offline")
        assert not link.connected


async def test_run_in_a_task_group_ends_on_close(broker: Broker) -> None:
    link = make_link(broker)
    async with asyncio.TaskGroup() as tg:
        task = tg.create_task(link.run())
        await wait_until(lambda: link.connected, what="connected")
        await link.close()
        assert task.done()
    assert task.exception() is None


# -- retained state and events across a broker restart -----------------------------------


async def test_retained_topics_are_restored_after_a_broker_restart(broker: Broker) -> None:
    assert not broker.persistence  # the broker forgets everything: only the link restores

    async with make_link(broker) as link:
        await wait_until(lambda: link.connected, what="connected")
        link.publish_retained("state", {"v": 1})
        link.publish_retained("target", '{"t":1}')
        link.publish_retained("state", {"v": 2})
        await wait_until(lambda: link.pending == 0, what="sent")
        broker.stop()
        await wait_until(lambda: not link.connected, what="disconnected")
        link.publish_retained("state", {"v": 3})  # while away: the newest must win
        published = link.published
        broker.start()
        # online + state + target
        await wait_until(
            lambda: link.connected and link.published >= published + 3, what="republished"
        )
        assert link.reconnects == 1
        assert link.last_error is not None
        with Observer(broker).connect(f"{BASE}/#") as late:
            await late.wait_for(lambda ms: len(ms) >= 3, what="retained topics")
            await asyncio.sleep(0.1)  # nothing else should come
            got = {m.topic: (m.text(), m.retain) for m in late.messages}
        assert got == {
            STATUS: ("online", True),
            f"{BASE}/state": ('{"v":3}', True),
            f"{BASE}/target": ('{"t":1}', True),
        }


async def test_events_while_the_broker_is_down_arrive_in_order_bounded(
    broker_factory: BrokerFactory,
) -> None:
    # Persistence on, for the observer's QoS 1 session only: it is offline while the
    # broker restarts and collects what the link flushes, so nothing depends on timing.
    b = broker_factory(persistence=True)
    events = f"{BASE}/events"

    obs = Observer(b, client_id="dashboard", clean_session=False).connect(events, qos=1)
    async with make_link(b, event_buffer=5) as link:
        await wait_until(lambda: link.connected, what="connected")
        link.publish_event({"n": -1})
        first = await obs.wait_topic(events)
        assert first[0].qos == 1
        obs.close()
        b.stop()
        await wait_until(lambda: not link.connected, what="disconnected")
        for n in range(8):
            link.publish_event({"n": n})
        assert link.events_dropped == 3  # bound 5: the three oldest went
        b.start()
        await wait_until(lambda: link.connected and link.pending == 0, what="flushed")
        with Observer(b, client_id="dashboard", clean_session=False).connect() as back:
            got = await back.wait_topic(events, count=5)
            await asyncio.sleep(0.1)
            got = back.on(events)
        assert [json.loads(m.payload)["n"] for m in got] == [3, 4, 5, 6, 7]
        assert all(m.qos == 1 for m in got)


# -- commands ------------------------------------------------------------------------------


async def test_valid_commands_come_out_and_answers_carry_the_id(broker: Broker) -> None:
    sent = [
        ("teach", {"id": "t1", "label": "rod 3", "refit": True}),
        ("zero", {"id": 2, "sensor": "angle", "value": -1.5}),
        ("zero", {"id": 2.5, "sensor": "lift", "value": 0}),
        ("abort", {"id": 3}),
        ("reload", {"id": "r"}),
        ("teach", {"id": 5}),
    ]
    expected = [
        Command("teach", "t1", TeachFields(label="rod 3", refit=True)),
        Command("zero", 2, ZeroFields(sensor="angle", value=-1.5)),
        Command("zero", 2.5, ZeroFields(sensor="lift", value=0.0)),
        Command("abort", 3, AbortFields()),
        Command("reload", "r", ReloadFields()),
        Command("teach", 5, TeachFields(label=None, refit=None)),
    ]

    async with make_link(broker, COMMISSIONING) as link:
        await wait_until(lambda: link.connected, what="connected")
        with Observer(broker).connect(f"{BASE}/cmd/+/result") as obs:
            for name, body in sent:
                obs.publish(f"{BASE}/cmd/{name}", json.dumps(body))
            got = [await next_command(link) for _ in sent]
            assert got == expected
            assert isinstance(got[2].fields, ZeroFields)
            assert isinstance(got[2].fields.value, float)
            await link.answer(got[0], ok=True, result={"point": 17})
            await link.answer(got[3], ok=False, error="nothing to abort")
            results = await obs.wait_for(lambda ms: len(ms) >= 2, what="answers")
            await asyncio.sleep(0.1)  # valid commands get no other result
            results = obs.messages
        assert [(m.topic, json.loads(m.payload)) for m in results] == [
            (f"{BASE}/cmd/teach/result", {"id": "t1", "ok": True, "result": {"point": 17}}),
            (f"{BASE}/cmd/abort/result", {"id": 3, "ok": False, "error": "nothing to abort"}),
        ]
        with pytest.raises(ValueError, match="needs an error"):
            await link.answer(got[0], ok=False)


BAD: list[tuple[str, bytes, object, str]] = [
    ("teach", b"not json", None, "not JSON"),
    ("teach", b"\xff\xfe", None, "not JSON"),
    ("teach", b"", None, "not JSON"),
    ("teach", b"[1, 2]", None, "JSON object"),
    ("teach", b'"id"', None, "JSON object"),
    ("abort", b"{}", None, "missing field 'id'"),
    ("abort", b'{"id": true}', None, "id must be"),
    ("abort", b'{"id": null}', None, "id must be"),
    ("abort", b'{"id": {"x": 1}}', None, "id must be"),
    ("abort", b'{"id": 7, "why": "x"}', 7, "unknown field 'why'"),
    ("reload", b'{"id": 14, "force": true}', 14, "unknown field 'force'"),
    ("teach", b'{"id": "a", "label": 5}', "a", "label"),
    ("teach", b'{"id": "b", "label": "' + b"x" * 65 + b'"}', "b", "label"),
    ("teach", b'{"id": "c", "refit": "yes"}', "c", "refit"),
    ("teach", b'{"id": "d", "refit": 1}', "d", "refit"),
    ("zero", b'{"id": 8, "sensor": "height", "value": 1}', 8, "sensor"),
    ("zero", b'{"id": 9, "sensor": "lift"}', 9, "missing field 'value'"),
    ("zero", b'{"id": 10, "sensor": "lift", "value": 1e999}', 10, "value"),
    ("zero", b'{"id": 11, "sensor": "lift", "value": NaN}', None, "not JSON"),
    ("zero", b'{"id": 12, "sensor": "lift", "value": "1.0"}', 12, "value"),
    ("fly", b'{"id": 13}', 13, "unknown command 'fly'"),
]


async def test_bad_payloads_get_an_error_result_and_never_come_out(broker: Broker) -> None:
    with Observer(broker).connect(f"{BASE}/cmd/+/result") as obs:
        # Left retained by some dashboard: re-delivered on every subscribe, so refused.
        obs.publish(f"{BASE}/cmd/abort", b'{"id": "stale"}', retain=True)
        async with make_link(broker, COMMISSIONING) as link:
            await wait_until(lambda: link.connected, what="connected")
            await obs.wait_for(lambda ms: len(ms) >= 1, what="retained refusal")
            for name, payload, _, _ in BAD:
                obs.publish(f"{BASE}/cmd/{name}", payload)
            obs.publish(f"{BASE}/cmd/reload", b'{"id": "sentinel"}')
            first = await next_command(link)
            assert first == Command("reload", "sentinel", ReloadFields())
            results = await obs.wait_for(lambda ms: len(ms) >= len(BAD) + 1, what="results")
        expected = [("abort", "stale", "retained")] + [(n, i, e) for n, _, i, e in BAD]
        assert len(results) == len(expected)
        for message, (name, command_id, error) in zip(results, expected, strict=True):
            body = json.loads(message.payload)
            assert message.topic == f"{BASE}/cmd/{name}/result", body
            assert body["id"] == command_id, body
            assert body["ok"] is False, body
            assert error in body["error"], body
            assert set(body) == {"id", "ok", "error"}


async def _motion_roundtrip(
    b: Broker, config: dict[str, Any], sent: list[tuple[str, bytes]]
) -> tuple[list[Command], list[dict[str, Any]]]:
    commands: list[Command] = []
    results: list[dict[str, Any]] = []

    with Observer(b).connect(f"{BASE}/cmd/+/result") as obs:
        async with make_link(b, config) as link:
            await wait_until(lambda: link.connected, what="connected")
            for name, payload in [*sent, ("abort", b'{"id": "sentinel"}')]:
                obs.publish(f"{BASE}/cmd/{name}", payload)
            while (command := await next_command(link)).id != "sentinel":
                commands.append(command)
            await asyncio.sleep(0.1)  # results are queued before the sentinel arrives
            results.extend(json.loads(m.payload) for m in obs.messages)

    return commands, results


MOTION = [("feed", b'{"id": 1, "rod": 3}'), ("unload", b'{"id": 2}')]


def _assert_motion_refused(roundtrip: tuple[list[Command], list[dict[str, Any]]], why: str) -> None:
    """Neither command of MOTION reached the gateway; both were answered, refused for `why`."""
    commands, results = roundtrip
    assert commands == []
    assert [r["id"] for r in results] == [1, 2]
    assert all(not r["ok"] and why in r["error"] for r in results)


async def test_motion_refused_without_credentials_even_when_allowed(broker: Broker) -> None:
    roundtrip = await _motion_roundtrip(broker, {"allow_motion_commands": True}, MOTION)
    _assert_motion_refused(roundtrip, "without credentials")


async def test_motion_refused_when_not_allowed(broker_factory: BrokerFactory) -> None:
    b = broker_factory(credentials=("dash", "s3cret"))
    roundtrip = await _motion_roundtrip(b, {"allow_motion_commands": False}, MOTION)
    _assert_motion_refused(roundtrip, "allow_motion_commands")


async def test_motion_accepted_with_credentials_and_allowed(broker_factory: BrokerFactory) -> None:
    b = broker_factory(credentials=("dash", "s3cret"))
    sent = [
        *MOTION,
        ("feed", b'{"id": 3, "rod": -1}'),
        ("feed", b'{"id": 4, "rod": "3"}'),
        ("feed", b'{"id": 5, "rod": 2.0}'),
        ("unload", b'{"id": 6, "speed": 1}'),
    ]
    commands, results = await _motion_roundtrip(b, {"allow_motion_commands": True}, sent)
    assert commands == [
        Command("feed", 1, MotionFields(rod=3)),
        Command("unload", 2, MotionFields(rod=None)),
    ]
    assert [r["id"] for r in results] == [3, 4, 5, 6]
    assert all(not r["ok"] for r in results)
    assert "rod" in results[0]["error"]
    assert "unknown field 'speed'" in results[3]["error"]


# -- failures are data ---------------------------------------------------------------------


async def test_wrong_credentials_are_recorded_not_raised(broker_factory: BrokerFactory) -> None:
    b = broker_factory(credentials=("dash", "s3cret"))

    link = make_link(b, {"password": "wrong"})
    async with link:
        await wait_until(lambda: len(link.recent_backoffs_s) >= 2, what="retries")
        assert not link.connected
        assert isinstance(link.last_error, MqttConnectError)
        assert "cannot connect" in str(link.last_error)
        assert link.stats().last_error == str(link.last_error)


async def test_tls_is_used_when_configured(broker: Broker) -> None:
    # The test broker speaks plain MQTT: a link that really does TLS cannot connect.
    context = ssl.create_default_context()
    link = make_link(broker, {"tls": True}, tls_context=context)
    async with link:
        await wait_until(lambda: link.last_error is not None, what="a TLS failure")
        assert isinstance(link.last_error, MqttConnectError)
        assert not link.connected


async def test_publishing_while_the_broker_is_away_never_raises() -> None:
    link = make_link(None, event_buffer=3, queue_size=2)  # nothing listens on the port
    async with link:
        await wait_until(lambda: link.last_error is not None, what="a connect failure")
        link.publish("sensors", {"h": 1})
        link.publish("sensors", b"raw")
        assert link.dropped == 2  # telemetry is not kept for later
        link.publish_retained("state", {"v": 1})
        for n in range(5):
            link.publish_event({"n": n})
        assert link.events_dropped == 2
        command = Command("abort", 1, AbortFields())
        for _ in range(3):
            await link.answer(command, ok=True)
        assert link.dropped == 3  # results are kept, up to queue_size
        assert link.pending == 1 + 3 + 2
        assert not link.connected
        for suffix in ("status", "cmd/feed", "a/+", "", "#"):
            with pytest.raises(ValueError, match="suffix"):
                link.publish_retained(suffix, "{}")
        with pytest.raises(ValueError, match="JSON"):
            link.publish_event({"x": object()})
        # Not a number goes out as null (compensation.finite_json), never raises.
        link.publish_event({"x": float("nan")})


async def test_backoff_grows_to_its_cap_with_full_jitter() -> None:
    top = FixedRandom(1.0)
    assert [backoff_delay_s(n, 0.1, 1.0, top) for n in range(6)] == pytest.approx(
        [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    )
    rng = random.Random(7)
    caps = [min(1.0, 0.1 * 2**n) for n in range(200)]
    fractions = [backoff_delay_s(n, 0.1, 1.0, rng) / cap for n, cap in enumerate(caps)]
    assert all(0.0 <= f < 1.0 for f in fractions)
    # spread over the whole range, not squeezed near the cap
    assert min(fractions) < 0.1
    assert max(fractions) > 0.9

    # The live link against a port nobody listens on, jitter taken out, then in.
    link = make_link(None, backoff_initial_s=0.01, backoff_max_s=0.08, rng=FixedRandom(0.5))
    async with link:
        await wait_until(lambda: len(link.recent_backoffs_s) >= 6, what="retries")
    assert list(link.recent_backoffs_s)[:6] == pytest.approx([0.005, 0.01, 0.02, 0.04, 0.04, 0.04])
    jittered = make_link(None, backoff_initial_s=0.01, backoff_max_s=0.02, rng=random.Random(3))
    async with jittered:
        await wait_until(lambda: len(jittered.recent_backoffs_s) >= 8, what="retries")
    delays = list(jittered.recent_backoffs_s)
    assert all(0.0 <= d <= 0.02 for d in delays)
    assert len(set(delays)) == len(delays)


def test_missing_mosquitto_skips_locally_and_fails_under_ci(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(broker_module, "find_mosquitto", lambda: None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="not installed"):
        broker_module.require_mosquitto()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="must not be skipped"):
        broker_module.require_mosquitto()
