"""The commissioning guide (interfaces §13): its pure core, `teach` idempotent by label,
and a whole commissioning run through `rodfeed commission --auto` against a real
Mosquitto, the gateway in process and a simulated rig the "operator" drives to the pose
the guide shows, killed midway and started again."""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

from compensation.kinematics import Chain
from compensation.planning import plan_poses
from compensation.teaching import (
    TeachingSet,
    format_query_csv,
    format_teaching_csv,
    parse_teaching_csv,
)
from compensation.validity import support_distance
from config import RodfeedConfig
from gateway.commissioning import guide
from gateway.commissioning.tui import render
from gateway.service.taught import MAX_SUMMARY_POSES, TeachingSummary
from tests.support.broker import Broker, BrokerFactory, free_port
from tests.support.cli import rodfeed
from tests.support.commissioning_rig import (
    OPERATOR,
    commissioning_rig,
    guide_process,
    teaching_labels,
)
from tests.support.gateway_harness import running_system, wait_for


def plan_bytes(n: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    sensors = np.column_stack(
        [rng.uniform(0, 400, n), rng.uniform(-440, 440, n), rng.uniform(-90, 90, n)]
    )
    return format_query_csv(sensors).encode()


# --- the pure core ----------------------------------------------------------------------


def test_plan_labels_name_the_plan_file_and_keep_one_in_five_back() -> None:
    data = plan_bytes(12)
    plan = guide.load_plan(data, "plan.csv", keep_back_every=5)
    assert len(plan.check) == 2
    assert len(plan.teach) == 10
    for pose in plan.poses:
        prefix = "check" if pose.kind == "check" else "plan"
        assert pose.label == f"{prefix}-{plan.plan_id}-{pose.index}"
    assert [p.index for p in plan.poses] == list(range(1, 13))  # the plan's order
    assert guide.load_plan(data, "again.csv", 5) == plan  # deterministic, by content
    other = guide.load_plan(plan_bytes(12, seed=1), "plan.csv", 5)
    assert other.plan_id != plan.plan_id
    assert not guide.load_plan(data, "plan.csv", keep_back_every=0).check
    with pytest.raises(ValueError, match="keep-back-every"):
        guide.load_plan(data, "plan.csv", keep_back_every=1)


SCALE = np.array([100.0, 100.0, 10.0])


@settings(max_examples=200, deadline=None)
@given(n=st.integers(2, 40), every=st.sampled_from([2, 3, 5, 7]), seed=st.integers(0, 2**16))
def test_the_kept_back_poses_are_the_ones_best_covered(n: int, every: int, seed: int) -> None:
    sensors = np.random.default_rng(seed).uniform(0, 1, (n, 3)) * [400, 880, 180] - [0, 440, 90]
    count = n // every
    back = guide.kept_back(sensors.tolist(), count, SCALE)
    assert len(back) == min(count, n - 1)
    # One at a time: the first is the pose nearest to any other (the lower row on a tie),
    # and each further one keeps the earlier ones back.
    steps = sensors / SCALE
    distance = np.linalg.norm(steps[:, None] - steps[None], axis=2) + np.diag([np.inf] * n)
    first = guide.kept_back(sensors.tolist(), 1, SCALE)
    assert first == {int(np.argmin(distance.min(axis=1)))}
    for k in range(1, len(back)):
        assert guide.kept_back(sensors.tolist(), k, SCALE) < guide.kept_back(
            sensors.tolist(), k + 1, SCALE
        )


def test_a_coverage_plan_keeps_back_poses_the_rest_covers(
    config: RodfeedConfig, chain: Chain
) -> None:
    # `rodfeed plan` spreads its poses for coverage: the kept-back ones must still be
    # within the support distance of the rest, or the check would be refused. (12 poses
    # have none to spare: the two kept back are at 4.9-5.3 steps from the other ten.)
    for seed in range(5):
        sensors = plan_poses(15, chain, config.working_range, seed=seed)
        plan = guide.load_plan(format_query_csv(sensors).encode(), "p", 5)
        taught = np.array([[p.height_mm, p.translation_mm, p.angle_deg] for p in plan.teach])
        checks = np.array([[p.height_mm, p.translation_mm, p.angle_deg] for p in plan.check])
        distance = support_distance(taught, checks, SCALE)
        assert np.all(distance <= config.compensation.max_support_distance)


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 25),
    every=st.sampled_from([0, 2, 3, 5, 7]),
    picks=st.lists(st.integers(0, 24), max_size=25),
    fitted=st.booleans(),
)
def test_next_pose_is_the_first_untaught_pose_for_the_fit(
    n: int, every: int, picks: list[int], fitted: bool
) -> None:
    plan = guide.load_plan(plan_bytes(n), "p", every)
    taught = {plan.poses[i % n].label for i in picks}
    prog = guide.progress(plan, taught, fitted=fitted)
    untaught = [p for p in plan.teach if p.label not in taught]
    assert prog.k == len(taught)
    assert prog.n == n
    if untaught:
        assert prog.phase == "teaching"
        assert prog.next == untaught[0]
    elif not fitted:
        assert prog.phase == "fitting"
        assert prog.next is None
    elif plan.check:
        assert prog.phase == "checking"
        assert prog.next == plan.check[0]
    else:
        assert prog.phase == "done"


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 25),
    every=st.sampled_from([0, 2, 5]),
    restarts=st.lists(st.booleans(), min_size=60, max_size=60),
)
def test_a_guide_restarted_at_any_step_teaches_every_pose_exactly_once(
    n: int, every: int, restarts: list[bool]
) -> None:
    """The guide's memory is the teaching file's labels only (and, for its checks, what
    it held since it started): however often it restarts, no pose twice, none lost."""
    plan = guide.load_plan(plan_bytes(n), "p", every)
    file_labels: list[str] = []
    fitted, checked = False, set[str]()
    for restart in restarts:
        if restart:  # killed: what it held in memory is gone
            fitted = fitted and not guide.fit_needed(plan, file_labels)
            checked = set()
        prog = guide.progress(plan, file_labels, fitted=fitted, checked=checked)
        if prog.phase == "done":
            break
        if prog.phase == "fitting":
            fitted = True
            continue
        assert prog.next is not None
        if prog.next.label not in file_labels:  # teach: idempotent by label
            file_labels.append(prog.next.label)
        if prog.next.kind == "check":
            checked.add(prog.next.label)
    else:
        prog = guide.progress(plan, file_labels, fitted=True, checked=set(file_labels))
    assert len(file_labels) == len(set(file_labels))
    if prog.phase == "done":
        assert sorted(file_labels) == sorted(p.label for p in plan.poses)
    # Every pose for the fit is in the file before the first kept-back one.
    kinds = [label.split("-")[0] for label in file_labels]
    assert kinds == sorted(kinds, key=lambda k: k == "check")


def test_no_refit_once_a_kept_back_pose_is_taught() -> None:
    plan = guide.load_plan(plan_bytes(10), "p", 5)
    taught = [p.label for p in plan.teach]
    assert guide.fit_needed(plan, taught)
    assert not guide.fit_needed(plan, [*taught, plan.check[0].label])


def test_distance_per_axis_and_tolerance() -> None:
    pose = guide.PlannedPose(1, "plan-x-1", "teach", 100.0, 20.0, 10.0)
    tol = guide.Tolerance(1.0, 1.0, 0.2)
    near = guide.distance(pose, (100.9, 19.2, 10.15), tol)
    assert near.within
    assert near.height_mm == pytest.approx(0.9)
    assert near.angle_deg == pytest.approx(0.15)
    assert not guide.distance(pose, (100.0, 20.0, 10.25), tol).within
    assert not guide.distance(pose, (101.1, 20.0, 10.0), tol).within


def test_stillness_restarts_when_the_rig_moves() -> None:
    still = guide.Stillness(guide.Tolerance(1.0, 1.0, 0.2))
    assert still.update(0.0, (0, 0, 0)) == 0.0
    assert still.update(0.6, (0.1, 0, 0.02)) == pytest.approx(0.6)
    assert still.update(1.2, (0.2, 0, 0.04)) == pytest.approx(1.2)
    assert still.update(1.3, (0.5, 0, 0)) == 0.0  # beyond a quarter of the tolerance
    assert still.update(2.0, (0.5, 0, 0)) == pytest.approx(0.7)


def test_verdict_ready_only_with_margin_and_says_why_not() -> None:
    good = [guide.CheckResult("a", 0.5, 0.2), guide.CheckResult("b", 1.2, 0.4)]
    ready = guide.verdict(good)
    assert ready.ready
    assert ready.position_max_mm == pytest.approx(1.2)
    assert "expected error" in ready.line()
    assert "ready for automatic feeding" in ready.line()
    near = guide.verdict([*good, guide.CheckResult("c", 1.8, 0.3)])  # within 2 mm, no margin
    assert not near.ready
    assert "1.80 mm" in near.reason
    tilted = guide.verdict([guide.CheckResult("a", 0.3, 0.9)])
    assert not tilted.ready
    assert "orientation" in tilted.reason
    refused = guide.verdict([*good, guide.CheckResult("c", None, None, "outside support")])
    assert not refused.ready
    assert "refused 1 of 3" in refused.reason
    assert not guide.verdict([]).ready


# --- teach, idempotent by label ---------------------------------------------------------


@pytest.mark.timeout(30)
async def test_teach_by_a_known_label_appends_nothing_and_answers_the_row(tmp_path: Path) -> None:
    async with running_system(tmp_path, model=None) as system:
        gateway = system.gateway
        first = await gateway.teach("plan-abc-1")
        assert first["already_taught"] is False
        moved_x = first["pose"]["x"] + 5.0  # another pose now
        system.robot.pose = replace(system.robot.pose, x_mm=moved_x)
        status = gateway.links.status
        await wait_for(
            lambda: status.latest is not None and abs(status.latest.pose.x_mm - moved_x) < 0.01,
            3.0,
        )
        again = await gateway.teach("plan-abc-1")
        assert again["already_taught"] is True
        assert again["pose"] == first["pose"]
        assert again["sensors"] == first["sensors"]
        other = await gateway.teach("plan-abc-2")
        assert other["pose"]["x"] == pytest.approx(moved_x, abs=0.01)
        summary = gateway.state_json()["teaching"]
        assert summary == {
            "rows": 2,
            "labels": ["plan-abc-1", "plan-abc-2"],
            "poses": [[round(v, 3) for v in first["sensors"].values()]] * 2,
            "poses_truncated": False,
        }
        assert gateway.state_json()["teaching"] is summary  # until the file changes
    teaching = parse_teaching_csv((tmp_path / "state" / "teach.csv").read_text())
    assert [v[0] for v in teaching.extra_values] == ["plan-abc-1", "plan-abc-2"]


def test_the_teaching_summary_carries_the_last_positions_read_once_per_change(
    tmp_path: Path,
) -> None:
    path = tmp_path / "teach.csv"
    rows = MAX_SUMMARY_POSES + 5
    sensors = np.column_stack(
        [np.linspace(0, 400, rows), np.full(rows, -0.00001), np.linspace(-90, 90, rows)]
    )
    labels = tuple((f"p{i}",) for i in range(rows))
    teaching = TeachingSet(sensors, np.zeros((rows, 6)), ("label",), labels)
    path.write_text(format_teaching_csv(teaching))

    async def in_the_loop() -> dict[str, object]:
        return TeachingSummary(path, None).get()

    assert asyncio.run(in_the_loop())["rows"] is None  # no I/O in the loop: unknown yet
    summary = TeachingSummary(path, None)
    got = summary.refresh()
    assert summary.get() is got
    assert (got["rows"], got["poses_truncated"]) == (rows, True)
    assert len(got["poses"]) == MAX_SUMMARY_POSES
    assert got["poses"][0] == [round(sensors[5, 0], 3), 0.0, round(sensors[5, 2], 3)]
    assert got["poses"][-1] == [400.0, 0.0, 90.0]  # no -0.0
    assert len(got["labels"]) == rows  # the guide's memory: every label
    assert summary.refresh() is got  # not read again while the file is the same
    path.write_text(format_teaching_csv(TeachingSet(sensors[:2], np.zeros((2, 6)))))
    again = summary.refresh()
    assert again == {
        "rows": 2,
        "labels": [],
        "poses": [[0.0, 0.0, -90.0], [round(sensors[1, 0], 3), 0.0, round(sensors[1, 2], 3)]],
        "poses_truncated": False,
    }
    path.unlink()
    assert summary.refresh() == {"rows": 0, "labels": [], "poses": [], "poses_truncated": False}


# --- a commissioning run ----------------------------------------------------------------


def test_commission_says_what_is_wrong_with_its_input(tmp_path: Path) -> None:
    missing = rodfeed("commission", tmp_path / "nope.csv", check=False)
    assert missing.returncode == 2
    assert "nope.csv" in missing.stderr
    plan = tmp_path / "plan.csv"
    plan.write_bytes(plan_bytes(6))
    split = rodfeed("commission", plan, "--keep-back-every", "1", check=False)
    assert split.returncode == 2
    assert "keep-back-every" in split.stderr
    config = tmp_path / "rodfeed.toml"
    config.write_text(f'[mqtt]\nenabled = true\nhost = "127.0.0.1"\nport = {free_port()}\n')
    down = rodfeed("commission", plan, "--config", config, "--auto", check=False)
    assert down.returncode == 1
    assert "start it again" in down.stderr
    assert len(down.stderr.splitlines()) == 1


def test_the_panel_shows_the_distance_and_when_within_tolerance() -> None:
    doc = {
        "plan": "plan.csv", "plan_id": "abcd1234", "phase": "teaching", "k": 3, "n": 12,
        "next": {"index": 4, "label": "plan-abcd1234-4", "kind": "teach",
                 "height_mm": 100.0, "translation_mm": 0.0, "angle_deg": 5.0},
        "distance": {"height_mm": 0.4, "translation_mm": -0.2, "angle_deg": 0.05},
        "within_tolerance": True, "still_s": 0.4, "auto": False, "message": "",
        "tolerance": {"height_mm": 1.0, "translation_mm": 1.0, "angle_deg": 0.2},
        "verdict": None,
    }  # fmt: skip
    console = Console(record=True, width=100)
    console.print(render(doc))
    text = console.export_text()
    assert "3 of 12" in text
    assert "+0.40 mm" in text
    assert "WITHIN TOLERANCE" in text
    assert "press Enter" in text
    console = Console(record=True, width=100)
    console.print(render({**doc, "within_tolerance": False}))
    assert "WITHIN" not in console.export_text()


@pytest.mark.timeout(90)
async def test_a_commissioning_run_through_the_guide_survives_being_killed(
    tmp_path: Path, broker_factory: BrokerFactory
) -> None:
    broker: Broker = broker_factory(credentials=OPERATOR)
    plan_path = tmp_path / "plan.csv"
    # 15 poses, 3 kept back: a plan spread for coverage has no pose to spare in 12 (the
    # two kept back would be at the edge of what the other ten support).
    rodfeed("plan", "--budget", "15", "--out", plan_path)
    plan = guide.load_plan(plan_path.read_bytes(), str(plan_path), 5)
    model_path = tmp_path / "model.json"
    teach_file = tmp_path / "state" / "teach.csv"
    outputs: dict[str, str] = {}

    started = time.monotonic()
    async with commissioning_rig(tmp_path, broker, plan, model_path):
        config_path = tmp_path / "rodfeed.toml"
        killed = guide_process(config_path, plan_path)
        await wait_for(lambda: len(teaching_labels(teach_file)) >= 4, 30.0, "4 poses")
        killed.kill()  # SIGKILL: nothing of the guide's memory survives
        outputs["killed"] = killed.communicate(timeout=10)[0]
        resumed = guide_process(config_path, plan_path)
        await wait_for(lambda: resumed.poll() is not None, 45.0, "the verdict")
        out, err = resumed.communicate(timeout=10)
        assert resumed.returncode == 0, err
        outputs["resumed"] = out
    lines = [json.loads(line) for line in outputs["resumed"].splitlines()]
    labels = teaching_labels(teach_file)
    # Every pose of the plan exactly once: none lost, none repeated.
    assert sorted(labels) == sorted(p.label for p in plan.poses)
    assert len(labels) == len(set(labels)) == 15
    # The fit came before the kept-back poses were taught, and left them out.
    assert [label.split("-")[0] for label in labels[-3:]] == ["check"] * 3
    document = json.loads(model_path.read_text())
    assert document["method"] == "kinematic"
    assert document["provenance"]["rows_used"] == 12, document["provenance"]
    # The restarted guide began where the first had stopped.
    assert lines[0]["k"] >= 4
    assert lines[0]["plan_id"] == plan.plan_id
    assert json.loads(outputs["killed"].splitlines()[0])["k"] == 0
    verdict = lines[-1]["verdict"]
    assert verdict["checked"] == 3, verdict
    assert 0 < verdict["position_mm"]["max"] < 2.0
    assert verdict["angle_deg"]["max"] < 1.0
    assert "expected error" in lines[-1]["line"]
    assert 0.9 < verdict["answers_of_working_range"] <= 1.0
    assert "of the working range" in lines[-1]["line"]
    assert " mm" in lines[-1]["line"]
    print(f"commissioning run: {time.monotonic() - started:.1f} s; {lines[-1]['line']}")
