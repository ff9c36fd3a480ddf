"""The nonces of signed commands: bound to a rig, kept over a restart (interfaces §14).

The gate over generated commands (a command signed for one rig, received by any rig;
nonces accepted, the gate restarted on the same file), then the store of the nonces,
`drivers.mqtt.nonces.NonceFile`, on its own: what it does with a torn line, a corrupt
or unreadable file, a symbolic link, a directory it cannot write, and how large it may
grow. End to end, through a real broker and the gateway:
tests/gateway/service/test_command_replay.py.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from config.links import MqttConfig
from drivers.mqtt.client import send_command
from drivers.mqtt.commands import (
    MAX_CLOCK_SKEW_S,
    Command,
    CommandGate,
    CommandRefusal,
    nonce_key,
    sign,
)
from drivers.mqtt.nonces import COMPACT_AFTER_LINES, NONCE_FILE, NonceFile
from tests.envelope import envelope

KEY = b"one-key-for-the-whole-fleet-0123456789"
RIG = "zdy4500lk-01"

# -- the gate, over generated commands ---------------------------------------------------

NOW = dt.datetime(2026, 12, 15, 20, 0, 0, tzinfo=dt.UTC)
rigs = st.sampled_from(["zdy4500lk-01", "zdy4500lk-02", "rig-a", "Rig-A", "rig-a ", "é"])
names = st.sampled_from(["teach", "zero", "refit", "reload", "feed", "unload"])
FIELDS: dict[str, dict[str, Any]] = {"zero": {"sensor": "lift", "value": 1.0}, "feed": {"rod": 1}}


def _gate(rig: str, nonces: Any = None) -> CommandGate:
    extra = {} if nonces is None else {"nonces": nonces}
    return CommandGate(
        allow_motion=True,
        allow_commissioning=True,
        has_credentials=True,
        key=KEY,
        rig_id=rig,
        **extra,
    )


def _signed(name: str, rig: str, nonce: str, now: dt.datetime = NOW) -> bytes:
    payload = sign(name, {"id": 1, **FIELDS.get(name, {})}, KEY, rig=rig, now=now, nonce=nonce)
    return json.dumps(payload).encode()


@envelope(examples=300)
@given(name=names, signed_for=rigs, received_by=rigs, nonce=st.text(min_size=1, max_size=20))
def test_a_signed_command_is_carried_out_by_the_rig_it_names_alone(
    name: str, signed_for: str, received_by: str, nonce: str
) -> None:
    parsed = _gate(received_by).parse(name, _signed(name, signed_for, nonce), now=NOW)
    if signed_for == received_by:
        assert isinstance(parsed, Command), parsed
    else:
        assert isinstance(parsed, CommandRefusal)
        assert "another rig" in parsed.error


@envelope(examples=200)
@given(
    name=names,
    nonces=st.lists(st.text(min_size=1, max_size=12), min_size=1, max_size=8, unique=True),
    later_s=st.floats(0.0, MAX_CLOCK_SKEW_S),
)
def test_no_nonce_accepted_before_a_restart_is_accepted_after_it(
    tmp_path_factory: pytest.TempPathFactory, name: str, nonces: list[str], later_s: float
) -> None:
    path = tmp_path_factory.mktemp("nonces") / NONCE_FILE
    before = _gate(RIG, NonceFile.load(path, NOW.timestamp()))
    for nonce in nonces:
        assert isinstance(before.parse(name, _signed(name, RIG, nonce), now=NOW), Command)
    restarted = NOW + dt.timedelta(seconds=later_s)
    after = _gate(RIG, NonceFile.load(path, restarted.timestamp()))
    for nonce in nonces:
        replay = after.parse(name, _signed(name, RIG, nonce), now=restarted)
        assert isinstance(replay, CommandRefusal)
        assert "used before" in replay.error
    fresh = after.parse(name, _signed(name, RIG, "a nonce never used", restarted), now=restarted)
    assert isinstance(fresh, Command), fresh


# -- the nonce file ----------------------------------------------------------------------


def test_a_line_torn_by_a_power_cut_is_of_a_command_never_carried_out(tmp_path: Path) -> None:
    path = tmp_path / NONCE_FILE
    kept = nonce_key("kept")
    path.write_text(f"{NOW.timestamp() + 20:.3f} {kept}\n{NOW.timestamp() + 20:.3f} 12ab")
    store = NonceFile.load(path, NOW.timestamp())
    assert store.problem is None
    assert store.refuse_before_s is None
    assert store.seen(kept, NOW.timestamp())
    # Rewritten without the torn end, so the next append starts a line of its own.
    assert path.read_text() == f"{NOW.timestamp() + 20:.3f} {kept}\n"


@pytest.mark.parametrize(
    "content", [b"not a nonce line\n", b"\x00\xff\xfe garbage\n" * 3, b"1 2 3\n"]
)
def test_a_corrupt_file_refuses_what_was_signed_before_the_skew_has_passed(
    tmp_path: Path, content: bytes
) -> None:
    path = tmp_path / NONCE_FILE
    path.write_bytes(content)
    store = NonceFile.load(path, NOW.timestamp())
    assert store.problem is not None
    assert str(path) in store.problem
    gate = _gate(RIG, store)
    old = gate.parse("reload", _signed("reload", RIG, "n1", NOW), now=NOW)
    assert isinstance(old, CommandRefusal)
    assert "record of used nonces" in old.error
    later = NOW + dt.timedelta(seconds=MAX_CLOCK_SKEW_S + 1)
    fresh = gate.parse("reload", _signed("reload", RIG, "n2", later), now=later)
    assert isinstance(fresh, Command), fresh
    # Replaced by what could be read: the next start knows its history again.
    assert NonceFile.load(path, later.timestamp()).problem is None


def test_a_nonce_that_cannot_be_kept_refuses_its_command(tmp_path: Path) -> None:
    # A directory in its place: neither read, nor replaced, nor appended to (as root too).
    path = tmp_path / NONCE_FILE
    (path / "in-the-way").mkdir(parents=True)
    store = NonceFile.load(path, NOW.timestamp())
    assert store.problem is not None
    later = NOW + dt.timedelta(seconds=MAX_CLOCK_SKEW_S + 1)
    parsed = _gate(RIG, store).parse("reload", _signed("reload", RIG, "n", later), now=later)
    assert isinstance(parsed, CommandRefusal)
    assert "could be replayed after a restart" in parsed.error
    assert str(path) in parsed.error


def test_a_symbolic_link_in_place_of_the_file_is_not_followed(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    path = tmp_path / NONCE_FILE
    path.symlink_to(victim)
    store = NonceFile.load(path, NOW.timestamp())
    assert store.problem is not None
    _gate(RIG, store).parse("reload", _signed("reload", RIG, "n"), now=NOW)
    assert victim.read_text() == "precious\n"


def test_the_file_stays_small_whatever_is_signed(tmp_path: Path) -> None:
    path = tmp_path / NONCE_FILE
    store = NonceFile.load(path, NOW.timestamp())
    gate = _gate(RIG, store)
    largest = 0
    for n in range(3 * COMPACT_AFTER_LINES):
        now = NOW + dt.timedelta(seconds=n * 0.1)
        assert isinstance(
            gate.parse("reload", _signed("reload", RIG, f"n{n}", now), now=now), Command
        )
        largest = max(largest, path.stat().st_size)
    # Live: the last 2 × skew / 0.1 s; the file at most twice that, or the compaction floor.
    line = len(f"{NOW.timestamp():.3f} {nonce_key('x')}\n")
    assert largest <= line * (max(COMPACT_AFTER_LINES, 2 * 601) + 1)


def test_a_store_holds_no_file_descriptor(tmp_path: Path) -> None:
    """Found by the envelope suites' long run: each store held its file open until it was
    closed, so stores that were dropped (one per example) ran the process out of
    descriptors."""
    before = len(os.listdir("/proc/self/fd"))
    for n in range(50):
        store = NonceFile.load(tmp_path / f"{n}-{NONCE_FILE}", NOW.timestamp())
        gate = _gate(RIG, store)
        assert isinstance(gate.parse("reload", _signed("reload", RIG, f"n{n}"), now=NOW), Command)
        del gate, store
    assert len(os.listdir("/proc/self/fd")) <= before


async def test_a_payload_signed_for_another_rig_is_not_even_sent() -> None:
    payload = sign("reload", {"id": 1}, KEY, rig="rig-a", now=NOW, nonce="n")
    nowhere = MqttConfig(enabled=True, host="127.0.0.1", port=9)
    with pytest.raises(ValueError, match="signed for rig 'rig-a'"):
        await send_command(nowhere, "rig-b", "reload", payload, timeout_s=1.0)
    with pytest.raises(ValueError, match="names rig 'rig-a'"):
        sign("reload", {"id": 1, "rig": "rig-a"}, KEY, rig="rig-b", now=NOW, nonce="n")
