"""`rodfeed dashboard` (interfaces §12), the pure parts: the state model fed by broker
messages, the refusal words, the password hash, logins and sessions. Its HTTP rules and
the page in a real browser are tests/gateway/dashboard/test_dashboard_http.py."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from config import ConfigError, load_config
from config.links import DashboardConfig
from gateway.dashboard import auth, words
from gateway.dashboard.model import BROKER, RIGS, SECTIONS, Dashboard, commissioning_view
from tests.support.dashboard import FAST, guide

RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"


def feed(model: Dashboard, kind: str, seq: int, **fields: Any) -> None:
    body = {"event": kind, "seq": seq, "time": "2026-05-01T10:00:00.000+00:00", **fields}
    model.apply(f"{BASE}/events", json.dumps(body).encode(), 1.0)


PLC = {"command": "feed", "sequence": 7, "rod": 1, "source": "plc"}


# -- the state model -----------------------------------------------------------------------


def test_rigs_are_listed_with_their_status_and_state() -> None:
    model = Dashboard()
    changed = model.apply(f"{BASE}/status", b"online", 0.0)
    assert (RIG, RIGS) in changed
    model.apply("rodfeed/other-rig/status", b"offline", 0.0)
    state = {"state": "degraded", "why": ["lift sensor stale"], "sensors": {}, "robot": {}}
    model.apply(f"{BASE}/state", json.dumps(state).encode(), 0.5)
    rigs = model.section("", RIGS, 1.0)
    assert [(r["rig"], r["status"], r["state"]) for r in rigs] == [
        ("other-rig", "offline", None),
        (RIG, "online", "degraded"),
    ]
    assert model.section(RIG, "state", 1.0)["why"] == ["lift sensor stale"]


@pytest.mark.parametrize("key", ["value", "value_mm"])
def test_sensors_merge_the_state_and_the_live_topic_whatever_the_value_is_called(
    key: str,
) -> None:
    model = Dashboard()
    lift = {key: 150.0, "age_ms": 3.0, "health": "ok", "count": 3105}
    state = {"time": "2026-12-22T12:00:00.000+00:00", "sensors": {"lift": lift}}
    model.apply(f"{BASE}/state", json.dumps(state).encode(), 10.0)
    # Each value says the gateway's time of the message that brought it.
    assert model.section(RIG, "sensors", 10.0)[0]["time"] == state["time"]
    live = {
        "time": "2026-12-22T12:00:00.500+00:00",
        "lift": {key: 151.25, "age_ms": 4.0, "health": "stale"},
    }
    changed = model.apply(f"{BASE}/sensors", json.dumps(live).encode(), 10.5)
    assert (RIG, "sensors") in changed
    [lift] = model.section(RIG, "sensors", 11.0)
    assert lift["value"] == 151.25
    assert lift["health"] == "stale"
    assert lift["unit"] == "mm"
    assert lift["count"] == 3105
    assert lift["time"] == live["time"]
    # The gateway's age, plus the time since it came.
    assert lift["age_ms"] == 504


def test_a_feed_goes_from_requested_to_placed() -> None:
    model = Dashboard()
    feed(model, "requested", 1, **PLC)
    assert model.section(RIG, "feeds", 0.0)[0]["ok"] is None
    feed(model, "sent", 2, **PLC, target={"x": 1.0})
    feed(model, "accepted", 3, **PLC)
    feed(model, "placed", 4, **PLC)
    [done] = model.section(RIG, "feeds", 0.0)
    assert (done["stage"], done["ok"], done["outcome"], done["target"]) == (
        "placed",
        True,
        "placed",
        {"x": 1.0},
    )
    assert done["name"] == "feed #7 (rod 1)"


def test_a_refusal_is_said_in_words_with_the_gateways_message() -> None:
    model = Dashboard()
    feed(model, "requested", 1, **PLC)
    feed(
        model,
        "refused",
        2,
        **PLC,
        reason=0x83,
        reason_name="robot_not_ready",
        message="e-stop pressed",
    )
    # Busy: refused before it was ever requested.
    feed(model, "refused", 3, sequence=8, source="plc", reason=0x88, reason_name="busy")
    busy, refused = model.section(RIG, "feeds", 0.0)
    assert refused["why"] == "the robot is not ready: e-stop pressed"
    assert busy["why"].startswith("the gateway is busy")
    log = model.section(RIG, "log", 0.0)["events"]
    assert log[1]["text"] == "feed #7 (rod 1) refused: the robot is not ready: e-stop pressed"
    assert log[1]["bad"] is True


def test_the_states_last_feed_stands_in_for_events_not_seen() -> None:
    model = Dashboard()
    last = {**PLC, "outcome": "sensor_stale", "code": 0x81, "message": "lift stale"}
    changed = model.apply(f"{BASE}/state", json.dumps({"last_feed": last}).encode(), 0.0)
    assert (RIG, "feeds") in changed
    [seen] = model.section(RIG, "feeds", 0.0)
    assert seen["why"] == "a sensor is stale or not healthy: lift stale"
    # The same feed again (the state is re-published every second): no second row.
    model.apply(f"{BASE}/state", json.dumps({"last_feed": last}).encode(), 1.0)
    assert len(model.section(RIG, "feeds", 0.0)) == 1


def test_taught_poses_and_missed_events() -> None:
    model = Dashboard()
    sensors = {"height_mm": 100.0, "translation_mm": 220.0, "angle_deg": -30.0}
    feed(model, "taught", 1, sensors=sensors, label="p1")
    feed(model, "taught", 5, sensors={"nothing": 1})
    taught = model.section(RIG, "taught", 0.0)
    assert taught["points"] == [{**sensors, "label": "p1", "time": "2026-05-01T10:00:00.000+00:00"}]
    assert taught["seen"] == 2
    assert model.section(RIG, "log", 0.0)["missed"] == 3
    # A restarted gateway counts from 1 again: nothing missed.
    feed(model, "state", 1, previous="starting", state="ready", why=[])
    assert model.section(RIG, "log", 0.0)["missed"] == 3


def test_the_guides_own_progress_is_read() -> None:
    body = json.loads(guide(4, 12, (120.0, 30.0, -12.5), distance={"height_mm": 0.4}))
    view = commissioning_view(body)
    assert view is not None
    assert (view["k"], view["n"], view["plan"]) == (4, 12, "plan.csv (3fa2c1d0)")
    assert view["next"] == {"height_mm": 120.0, "translation_mm": 30.0, "angle_deg": -12.5}
    assert view["next_label"] == "plan-3fa2c1d0-5"
    assert view["distance"] == {"height_mm": 0.4}
    done = {**body, "phase": "done", "next": None, "verdict": {"ready": True, "line": "ok"}}
    view = commissioning_view(done)
    assert view is not None
    assert view["verdict"] == {"ready": True, "line": "ok"}
    assert view["next"] is None


def test_the_commissioning_guide_is_read_whatever_its_names() -> None:
    body = {
        "plan_id": "a1b2",
        "N": 12,
        "k": 3,
        "next_pose": {"height_mm": 120.0, "translation_mm": 0.0, "angle_deg": 15.0},
        "distance": {"height_mm": 4.0, "angle_deg": 0.5},
        "within_tolerance": False,
        "phase": "teaching",
        "operator_note": "watch the hoses",
    }
    view = commissioning_view(body)
    assert view is not None
    assert (view["plan"], view["n"], view["k"], view["phase"]) == ("a1b2", 12, 3, "teaching")
    assert view["next"] == body["next_pose"]
    assert view["more"] == {"operator_note": "watch the hoses"}
    model = Dashboard()
    model.apply(f"{BASE}/commissioning", json.dumps(body).encode(), 0.0)
    assert model.section(RIG, "taught", 0.0)["k"] == 3
    # The guide clears its retained progress with an empty payload.
    model.apply(f"{BASE}/commissioning", b"", 1.0)
    assert model.section(RIG, "commissioning", 1.0) is None


def test_what_is_not_for_the_dashboard_is_ignored() -> None:
    model = Dashboard()
    assert model.apply("rodfeed/r/cmd/feed", b"{}", 0.0) == set()
    assert model.apply("other/r/state", b"{}", 0.0) == set()
    model.apply("rodfeed/r/state", b"{not json", 0.0)
    model.apply("rodfeed/r/state", b"[1, 2]", 0.0)
    assert model.ignored == 4
    assert model.section("r", "state", 0.0)["state"] is None


TOPIC = st.sampled_from(["status", "state", "sensors", "events", "commissioning", "target"])
JSON = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(
                [
                    "event",
                    "seq",
                    "sensors",
                    "lift",
                    "value",
                    "value_mm",
                    "age_ms",
                    "health",
                    "why",
                    "state",
                    "robot",
                    "last_feed",
                    "outcome",
                    "command",
                    "sequence",
                    "source",
                    "reason",
                    "N",
                    "k",
                    "next_pose",
                    "distance",
                    "verdict",
                    "height_mm",
                    "angle_deg",
                ]
            ),
            inner,
            max_size=6,
        )
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(messages=st.lists(st.tuples(TOPIC, JSON | st.binary(max_size=20)), max_size=12))
def test_no_message_breaks_the_model_and_every_section_is_json(
    messages: list[tuple[str, Any]],
) -> None:
    model = Dashboard()
    for n, (topic, body) in enumerate(messages):
        raw = body if isinstance(body, bytes) else json.dumps(body).encode()
        model.apply(f"rodfeed/r/{topic}", raw, float(n))
    for section in (RIGS, BROKER, *SECTIONS):
        json.dumps(model.section("r", section, 100.0), allow_nan=False)


def test_model_sections_stay_bounded() -> None:
    model = Dashboard()
    for n in range(300):
        model.apply(f"rodfeed/rig{n}/status", b"online", 0.0)
    assert len(model.rigs) == 256
    model = Dashboard()
    for n in range(100):
        feed(model, "requested", n + 1, command="feed", sequence=n, source="plc")
    assert len(model.section(RIG, "feeds", 0.0)) == 12
    assert len(model.section(RIG, "log", 0.0)["events"]) == 40


READY = {
    "state": "ready",
    "why": [],
    "robot": {"connected": True, "mode": "remote", "servo": True, "estop": False},
    "sensors": {"lift": {"value_mm": 150.0, "age_ms": 3.0, "health": "ok"}},
}


def test_a_state_too_large_to_read_is_said_and_the_last_state_is_not_shown_as_now() -> None:
    """The rig reported fault and e-stop in a state above the limit: the page must not
    go on showing the last state it could read (ready, e-stop clear) as if it were now."""
    model = Dashboard()  # the shipped state period, 1 s
    model.apply(f"{BASE}/status", b"online", 0.0)
    model.apply(f"{BASE}/state", json.dumps(READY).encode(), 1.0)
    fresh = model.section(RIG, "state", 1.5)
    assert (fresh["state"], fresh["stale"], fresh["problems"]) == ("ready", False, [])
    fault = {**READY, "state": "fault", "robot": {"estop": True}, "why": ["x" * 300_000]}
    changed = model.apply(f"{BASE}/state", json.dumps(fault).encode(), 2.0)
    assert {(RIG, "state"), (RIG, RIGS)} <= changed
    shown = model.section(RIG, "state", 12.0)
    assert shown["stale"] is True
    [problem] = shown["problems"]
    assert problem["topic"] == "state"
    assert problem["text"].startswith("state too large (")
    assert "256 KiB" in problem["text"]
    assert problem["since_s_ago"] == 10.0
    [rig] = model.section("", RIGS, 12.0)
    assert rig["problem"] is True
    assert rig["stale"] is True
    # A state it can read again ends it.
    model.apply(f"{BASE}/state", json.dumps(READY).encode(), 13.0)
    again = model.section(RIG, "state", 13.0)
    assert (again["stale"], again["problems"]) == (False, [])
    for bad, said in ((b"{not json", "not JSON"), (b"[1]", "not a JSON object")):
        model.apply(f"{BASE}/state", bad, 14.0)
        assert said in model.section(RIG, "state", 14.0)["problems"][0]["text"]


def test_a_rig_that_says_nothing_goes_stale_after_three_state_periods() -> None:
    model = Dashboard(state_period_s=0.5)
    assert model.stale_after_s == 3 * 0.5 + 2.0
    model.apply(f"{BASE}/status", b"online", 0.0)
    model.apply(f"{BASE}/state", json.dumps(READY).encode(), 10.0)
    assert model.sweep(10.0) != set()  # the first sweep says what it found
    assert model.sweep(11.0) == set()
    assert model.section(RIG, "state", 13.4)["stale"] is False
    [lift] = model.section(RIG, "sensors", 13.4)
    assert lift["stale"] is False
    assert lift["stale_after_ms"] == 3500
    # Nothing comes: at 3.5 s the state and its sensors are stale, and a sweep says so.
    assert model.section(RIG, "state", 13.6)["stale"] is True
    assert model.section(RIG, "sensors", 13.6)[0]["stale"] is True
    assert {(RIG, "state"), (RIG, "sensors"), (RIG, RIGS)} <= model.sweep(13.6)
    assert model.sweep(14.0) == set()
    # Live sensors keep the sensors fresh, not the state.
    live = {"lift": {"value_mm": 151.0, "age_ms": 2.0, "health": "ok"}}
    model.apply(f"{BASE}/sensors", json.dumps(live).encode(), 20.0)
    assert model.section(RIG, "sensors", 20.5)[0]["stale"] is False
    assert model.section(RIG, "state", 20.5)["stale"] is True
    # A gateway that went offline: what it said last is not now.
    model.apply(f"{BASE}/state", json.dumps(READY).encode(), 21.0)
    model.apply(f"{BASE}/status", b"offline", 21.0)
    assert model.section(RIG, "state", 21.0)["stale"] is True
    assert model.section(RIG, "sensors", 21.0)[0]["stale"] is True


async def test_large_payloads_are_parsed_off_the_event_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from config.links import MqttConfig  # noqa: PLC0415
    from gateway.dashboard import fields  # noqa: PLC0415
    from gateway.dashboard.mqtt_side import BrokerWatch  # noqa: PLC0415

    model = Dashboard()
    watch = BrokerWatch(MqttConfig(), model, lambda _changes: None)
    threaded: list[int] = []
    to_thread = asyncio.to_thread

    async def counted(function: Any, *args: Any) -> Any:
        threaded.append(len(args[0]))
        return await to_thread(function, *args)

    monkeypatch.setattr(asyncio, "to_thread", counted)
    big = {**READY, "why": ["y" * 100] * 1000}
    small = json.dumps(READY).encode()
    large = json.dumps(big).encode()
    assert len(small) < fields.THREAD_PARSE_BYTES < len(large) < fields.MAX_PAYLOAD_BYTES

    await watch.take(f"{BASE}/state", small)
    await watch.take(f"{BASE}/state", large)
    await watch.take(f"{BASE}/status", b"online")
    assert threaded == [len(large)]
    assert len(model.section(RIG, "state", 0.0)["why"]) == 1000


def test_reason_words_cover_every_refusal_of_the_plc_answer() -> None:
    from drivers.can.encoders import SensorHealth  # noqa: PLC0415
    from drivers.can.plc_frames import Outcome  # noqa: PLC0415

    for outcome in Outcome:
        if outcome.is_failure:
            assert outcome.name.lower() in words.REASONS
            assert words.reason_name(int(outcome)) == outcome.name.lower()
    # The names a refusal has beyond its outcome's (an EMCY is 0x81 too).
    for health in SensorHealth:
        if health.refusal_name is not None:
            assert health.refusal_name in words.REASONS


def test_the_gateways_own_words_are_shown_for_device_and_traffic_events() -> None:
    for kind in sorted(words.MESSAGE_EVENTS):
        line = words.describe_event({"event": kind, "message": "node 0x11 says so", "node": 17})
        assert line == f"{kind.replace('-', ' ')}: node 0x11 says so"


# -- the password hash ---------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(password=st.text(min_size=1, max_size=40), other=st.text(min_size=1, max_size=40))
def test_a_hash_checks_its_password_and_no_other(password: str, other: str) -> None:
    text = auth.hash_password(password, **FAST)
    stored = auth.parse_hash(text)
    assert stored.text() == text
    assert auth.check_password(password, stored)
    assert auth.check_password(other, stored) == (other == password)
    # The configuration takes it; the password itself is never in it.
    assert DashboardConfig(operator_password_hash=text).operator_password_hash == text
    # (After the scheme and its three cost numbers, which a password "1" may equal.)
    assert password not in text.split("$")[4:]


def test_the_default_cost_and_a_fresh_salt() -> None:
    first, second = auth.hash_password("hunter22"), auth.hash_password("hunter22")
    assert first != second
    assert first.startswith(f"scrypt${2**14}$8$1$")
    assert auth.check_password("hunter22", auth.parse_hash(second))


@pytest.mark.parametrize(
    "text",
    [
        "hunter22",
        "scrypt$16$8$1$c2FsdHNhbHQ=",
        "scrypt$15$8$1$c2FsdHNhbHQ=$" + "A" * 44,  # n not a power of two
        f"scrypt${2**22}$8$1$c2FsdHNhbHQ=$" + "A" * 44,  # too costly
        "scrypt$16$8$1$!!!$" + "A" * 44,
        "bcrypt$16$8$1$c2FsdHNhbHQ=$" + "A" * 44,
    ],
)
def test_what_is_not_a_usable_hash_is_refused(text: str) -> None:
    with pytest.raises(auth.PasswordHashError):
        auth.parse_hash(text)


def test_the_configuration_refuses_a_password_and_commands_without_a_login(
    tmp_path: Path,
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text('[dashboard]\noperator_password_hash = "hunter22"\n')
    with pytest.raises(ConfigError, match="not a password hash") as caught:
        load_config(path, environ={})
    assert "hunter22" not in str(caught.value)
    path.write_text("[dashboard]\nallow_commands = true\n")
    with pytest.raises(ConfigError, match="operator_password_hash"):
        load_config(path, environ={})


def test_login_limits_count_attempts_per_address_and_never_lock_out_others() -> None:
    limiter = auth.LoginLimiter(per_client=3, window_s=60.0)
    # Counted when reserved (before the check): three at once are all "a" gets.
    assert [limiter.reserve("a", 0.0) for _ in range(4)][:3] == [0.0, 0.0, 0.0]
    assert limiter.reserve("a", 3.0) == pytest.approx(57.0)
    assert limiter.wait_s("a", 3.0) == pytest.approx(57.0)
    # Any number of other addresses failing never makes "d" wait.
    for client in "bcefghijkl":
        for _ in range(3):
            limiter.reserve(client, 3.0)
    assert limiter.reserve("d", 4.0) == 0
    limiter.succeeded("d")
    assert limiter.wait_s("a", 61.0) == 0
    # The right password clears its address.
    limiter.succeeded("b")
    assert limiter.reserve("b", 5.0) == 0


def test_the_login_table_is_bounded() -> None:
    limiter = auth.LoginLimiter(per_client=1, window_s=60.0, max_clients=100)
    for i in range(1000):
        limiter.reserve(f"10.0.{i // 256}.{i % 256}", 0.0)
    assert len(limiter._attempts) == 100


def test_the_hosts_the_page_answers_to() -> None:
    from gateway.dashboard import hosts  # noqa: PLC0415

    loopback = hosts.policy_for("127.0.0.1", (), "rig-pc")
    assert all(loopback.allows(hosts.host_of(h)) for h in ("localhost:8080", "[::1]:80"))
    assert not loopback.allows(hosts.host_of("rig-pc:8080"))
    assert not loopback.allows(hosts.host_of("10.0.0.5"))
    one = hosts.policy_for("10.0.0.5", (), "rig-pc")
    assert one.allows("10.0.0.5")
    assert not one.allows("10.0.0.6")
    every = hosts.policy_for("0.0.0.0", (), "Rig-PC")
    assert every.allows(hosts.host_of("10.0.0.6:8080"))
    assert every.allows(hosts.host_of("[fe80::1]:8080"))
    assert every.allows(hosts.host_of("rig-pc."))
    assert not every.allows(hosts.host_of("rebind.evil.example"))
    listed = hosts.policy_for("0.0.0.0", ("Rig-PC.control.example",), "rig-pc")
    assert listed.allows(hosts.host_of("rig-pc.control.example:443"))
    assert not listed.allows(hosts.host_of("10.0.0.6"))
    for header in (None, "", "a b", "a/b", "[::1", "::1", "host:port", "a@b", "x" * 400):
        assert hosts.host_of(header) is None, header
    assert hosts.same_origin("http://localhost:8080", "localhost:8080", secure=False)
    assert hosts.same_origin("https://localhost", "localhost:443", secure=True)
    assert not hosts.same_origin("http://localhost:8080", "localhost:8080", secure=True)
    assert not hosts.same_origin("http://localhost:8081", "localhost:8080", secure=False)
    assert not hosts.same_origin("http://evil.example", "localhost:8080", secure=False)
    assert not hosts.same_origin("http://localhost:99999", "localhost:8080", secure=False)


@given(header=st.text(max_size=60), origin=st.text(max_size=60))
def test_no_host_or_origin_header_breaks_the_check(header: str, origin: str) -> None:
    from gateway.dashboard import hosts  # noqa: PLC0415

    policy = hosts.policy_for("0.0.0.0", (), "rig-pc")
    assert isinstance(policy.allows(hosts.host_of(header)), bool)
    assert isinstance(hosts.same_origin(origin, header, secure=False), bool)


def test_sessions_expire_and_close() -> None:
    sessions = auth.Sessions(lifetime_s=10.0, limit=2)
    one = sessions.open(0.0)
    assert sessions.get(one.token, 5.0) is one
    assert sessions.valid_csrf(one, one.csrf)
    assert not sessions.valid_csrf(one, "x")
    assert sessions.get(one.token, 10.0) is None
    two, three, four = sessions.open(11.0), sessions.open(12.0), sessions.open(13.0)
    assert sessions.get(two.token, 13.0) is None  # the oldest went first
    sessions.close(three.token)
    assert sessions.get(three.token, 13.0) is None
    assert sessions.get(four.token, 13.0) is four
