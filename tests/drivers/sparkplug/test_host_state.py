"""The primary host's STATE (Sparkplug 3.0) as the edge node reads and follows it, and
the topic namespace's ids."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.sparkplug.host import MAX_STATE_BYTES, HostState, HostVerdict, HostWatch, parse_state
from drivers.sparkplug.topics import NodeTopics, check_id, state_topic


def state(online: bool, stamp: int) -> bytes:
    return json.dumps({"online": online, "timestamp": stamp}).encode()


def test_a_state_is_json_with_online_and_timestamp() -> None:
    assert parse_state(state(True, 1_700_000_000_000)) == HostState(True, 1_700_000_000_000)
    assert parse_state(b'{"online": false, "timestamp": 0, "bdSeq": 3}') == HostState(False, 0)


@pytest.mark.parametrize(
    "raw",
    [
        b"ONLINE",  # before 3.0
        b"OFFLINE",
        b"",
        b"\xff\xfe",
        b"[]",
        b"null",
        b'{"online": "true", "timestamp": 1}',
        b'{"online": 1, "timestamp": 1}',
        b'{"online": true}',
        b'{"timestamp": 1}',
        b'{"online": true, "timestamp": true}',
        b'{"online": true, "timestamp": 1.5}',
        b'{"online": true, "timestamp": -1}',
        b'{"online": true, "timestamp": 9223372036854775808}',
        b'{"online": true, "timestamp": NaN}',
        b'{"online": true, "timestamp": 1' + b" " * MAX_STATE_BYTES + b"}",
        b"[" * 100_000,
        json.dumps({f"k{i}": i for i in range(20)} | {"online": True, "timestamp": 1}).encode(),
    ],
)
def test_anything_else_is_no_state(raw: bytes) -> None:
    assert parse_state(raw) is None


@given(st.binary(max_size=256))
def test_no_bytes_make_the_state_reader_raise(raw: bytes) -> None:
    result = parse_state(raw)
    assert result is None or isinstance(result, HostState)


def test_an_older_state_is_ignored_and_an_equal_one_is_taken() -> None:
    watch = HostWatch()
    assert watch.observe(state(True, 100)) is HostVerdict.ONLINE
    # The will of the host's previous session, delivered late: older, ignored.
    assert watch.observe(state(False, 50)) is HostVerdict.IGNORED
    assert watch.online
    # The will of this session carries the birth's timestamp: taken.
    assert watch.observe(state(False, 100)) is HostVerdict.OFFLINE
    assert not watch.online
    assert watch.observe(b"garbage") is HostVerdict.IGNORED
    assert watch.observe(state(True, 200)) is HostVerdict.ONLINE
    assert watch.ignored == 2


def test_the_first_state_of_a_session_is_taken_whatever_its_time() -> None:
    assert HostWatch().observe(state(True, 0)) is HostVerdict.ONLINE


def test_topics_of_a_node() -> None:
    topics = NodeTopics("rodfeed", "zdy4500lk-01")
    assert topics.nbirth == "spBv1.0/rodfeed/NBIRTH/zdy4500lk-01"
    assert topics.ndeath == "spBv1.0/rodfeed/NDEATH/zdy4500lk-01"
    assert topics.ndata == "spBv1.0/rodfeed/NDATA/zdy4500lk-01"
    assert topics.ncmd == "spBv1.0/rodfeed/NCMD/zdy4500lk-01"
    assert state_topic("scada") == "spBv1.0/STATE/scada"


@pytest.mark.parametrize("bad", ["", "a/b", "a+", "#", "a\x00", "a\nb", "\x7f", "x" * 65])
def test_an_id_is_one_topic_level(bad: str) -> None:
    with pytest.raises(ValueError, match="one MQTT topic level"):
        check_id(bad, "group_id")
    with pytest.raises(ValueError, match="edge_node_id"):
        NodeTopics("g", bad)
