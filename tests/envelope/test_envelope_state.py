"""Interfaces §14, the `state` document: generated hostile inputs against its bound.

Whatever the teaching file holds (rows, labels of any length and any characters,
numbers at the ends of the float range), whatever text, numbers and nesting the links
and the files put into the other parts, the `state` as `gateway.telemetry.publish` writes it is at
most `gateway.service.state.MAX_STATE_BYTES`, and what a page must never get wrong (the state,
the e-stop, each sensor's health) is whole. End to end: tests/gateway/service/test_state_bound.py.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from compensation.teaching import TeachingSet, format_teaching_csv
from drivers.can.canopen_frames import NmtState
from drivers.can.devices import DeviceIdentity
from drivers.can.encoders import SensorHealth, SensorReading, SensorSnapshot
from drivers.efort.telegram import RobotMode, RobotStatus
from gateway.service.bounded import ELLIPSIS, Fitted, fit, json_size
from gateway.service.state import MAX_STATE_BYTES, RobotView, StateView, state_document
from gateway.service.taught import LABELS_BYTES, TEACHING_BYTES, TeachingSummary
from gateway.shared.rig_values import GatewayState
from tests.envelope import envelope
from tests.support.state_document import WORST_LABEL, published, teaching_file

# -- the teaching summary ----------------------------------------------------------------

labels = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\r\n,\"'"),
    max_size=200,
)


@envelope(examples=60)
@given(
    rows=st.lists(labels, min_size=1, max_size=400),
    heights=st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False),
)
def test_the_teaching_summary_fits_its_budget_whatever_the_file_holds(
    tmp_path_factory: pytest.TempPathFactory, rows: list[str], heights: float
) -> None:
    path = tmp_path_factory.mktemp("teach") / "teach.csv"
    n = len(rows)
    sensors = np.column_stack(
        [np.full(n, heights), np.linspace(-1e9, 1e9, n), np.full(n, -2.2250738585072014e-308)]
    )
    path.write_text(
        format_teaching_csv(
            TeachingSet(sensors, np.zeros((n, 6)), ("label",), tuple((r,) for r in rows))
        )
    )
    summary = TeachingSummary(path, None).get()
    assert isinstance(summary, Fitted)
    assert len(published(summary)) <= summary.size <= TEACHING_BYTES
    if "problem" in summary:  # a label the CSV reader cannot take back: said, bounded
        assert summary["rows"] is None
        return
    assert summary["rows"] == n
    given_labels = [r for r in rows if r]
    kept = summary["labels"]
    # The newest ones, in file order; a label cut short says so with its ellipsis.
    assert len(kept) <= len(given_labels)
    for got, label in zip(kept, given_labels[len(given_labels) - len(kept) :], strict=True):
        assert got == label or (got.endswith(ELLIPSIS) and label.startswith(got[:-1]))
    assert summary.get("labels_truncated", False) == (len(kept) < len(given_labels))
    assert json_size(kept) <= LABELS_BYTES


# -- the whole document ------------------------------------------------------------------

hostile_text = st.text(max_size=3000) | st.builds(
    lambda c, n: c * n, st.sampled_from(["\U0001f600", "\x00", '"', "é", "a"]), st.integers(0, 9000)
)
json_leaf = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**40), max_value=10**40)
    | st.floats()
    | hostile_text
)
json_value = st.recursive(
    json_leaf,
    lambda inner: (
        st.lists(inner, max_size=40)
        | st.dictionaries(st.text(max_size=300) | st.sampled_from(["age_ms", "x_mm"]), inner,
                          max_size=40)
    ),
    max_leaves=400,
)  # fmt: skip
identities = st.none() | st.builds(
    DeviceIdentity,
    device_type=st.none() | st.integers(0, 2**32 - 1),
    vendor_id=st.none() | st.integers(0, 2**32 - 1),
    product_code=st.none() | st.integers(0, 2**32 - 1),
    revision=st.none() | st.integers(0, 2**32 - 1),
    serial_number=st.none() | st.integers(0, 2**32 - 1),
)


def _reading(name: str) -> st.SearchStrategy[SensorReading]:
    return st.builds(
        SensorReading,
        name=st.just(name),
        node_id=st.integers(1, 127),
        unit=st.just("mm"),
        health=st.sampled_from(SensorHealth),
        count=st.none() | st.integers(-(2**40), 2**40),
        value=st.none() | st.floats(),
        age_ms=st.none() | st.floats(),
        nmt_state=st.none() | st.sampled_from(NmtState),
        heartbeat_age_ms=st.none() | st.floats(),
        detail=hostile_text,
        identity=identities,
        emergency=st.none() | st.tuples(st.integers(0, 0xFFFF), st.integers(0, 0xFF)),
    )


snapshots = st.builds(
    SensorSnapshot,
    taken_s=st.floats(0, 1e6),
    lift=_reading("lift"),
    translation=_reading("translation"),
    angle=_reading("angle"),
)
statuses = st.none() | st.builds(
    RobotStatus,
    estop_clear=st.booleans(),
    alarm_active=st.booleans(),
    servo_enabled=st.booleans(),
    mode=st.sampled_from(RobotMode),
    project_name=hostile_text,
)


@pytest.fixture(scope="module")
def worst_teaching(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The summary of 100 000 rows of the worst labels: the teaching part at its largest."""
    path = tmp_path_factory.mktemp("worst") / "teach.csv"
    teaching_file(path, 100_000, WORST_LABEL)
    return TeachingSummary(path, None).get()


@envelope(examples=40)
@given(
    state=st.sampled_from(GatewayState),
    why=st.lists(hostile_text, max_size=12).map(tuple),
    snapshot=snapshots,
    zeroed_at=st.dictionaries(st.sampled_from(["lift", "translation", "angle"]), hostile_text),
    status=statuses,
    not_ready=st.none() | hostile_text,
    can=st.dictionaries(st.text(max_size=20), json_value, max_size=8),
    model=st.none() | st.dictionaries(st.text(max_size=40), json_value, max_size=12),
    warnings=st.dictionaries(hostile_text, hostile_text, max_size=12),
    last_feed=st.none() | st.dictionaries(st.text(max_size=40), json_value, max_size=12),
    extra=st.dictionaries(st.text(max_size=30), json_value, max_size=6),
)
def test_the_state_document_stays_under_its_bound_and_keeps_the_state_and_estop(
    worst_teaching: dict[str, Any],
    state: GatewayState,
    why: tuple[str, ...],
    snapshot: SensorSnapshot,
    zeroed_at: dict[str, str],
    status: RobotStatus | None,
    not_ready: str | None,
    can: dict[str, Any],
    model: dict[str, Any] | None,
    warnings: dict[str, str],
    last_feed: dict[str, Any] | None,
    extra: dict[str, Any],
) -> None:
    view = StateView(
        state=state,
        why=why,
        time="2026-12-15T20:00:00.000+00:00",
        snapshot=snapshot,
        zeroed_at=zeroed_at,
        robot=RobotView(status is not None, status, not_ready),
        can=can,
        model=model,
        warnings=warnings,
        last_feed=last_feed,
        extra={
            **{k: v for k, v in extra.items() if k != "teaching"},
            "version": "0.1.0",
            "teaching": worst_teaching,
        },
    )
    document = state_document(view)
    assert len(published(document)) <= MAX_STATE_BYTES
    # What a page must never get wrong is whole, whatever came with it.
    assert document["state"] == state.value
    assert document["robot"]["estop"] == (None if status is None else not status.estop_clear)
    assert document["robot"]["connected"] == (status is not None)
    for reading in snapshot.readings:
        assert document["sensors"][reading.name]["health"] == reading.health.value
    assert document["teaching"] is worst_teaching  # fitted once, passed on as it is


# -- the fitting itself ------------------------------------------------------------------


@envelope(examples=120)
@given(value=json_value, budget=st.integers(4, 20_000), text_bytes=st.integers(1, 2000))
def test_a_fitted_value_never_exceeds_its_budget(value: Any, budget: int, text_bytes: int) -> None:
    fitted = fit(value, budget, text_bytes=text_bytes)
    assert len(published({"k": fitted})) - len('{"k": }') <= budget
    json.dumps(fitted, allow_nan=False)  # no NaN, no infinity


def test_what_fits_is_kept_as_it_is() -> None:
    value = {"a": [1, 2.5, "x", None, True], "b": {"c": "é"}, "age_ms": 12.0}
    assert fit(value, 10_000) == value
    assert fit("x" * 100, 20) == "x" * 12 + ELLIPSIS  # "xxxxxxxxxxxx\u2026": 20 bytes
    assert fit(math.nan, 100) is None
    assert fit(10**30, 100) == 10**30  # fits as it is
    assert fit([1, 10**30], 20) == [1, None]  # an integer beyond ±10^18 is cut first
    assert fit({"age_ms": 1e20}, 100) == {"age_ms": None}  # tidy would make 21 digits
