"""The page follows a real commissioning run (interfaces §12–§13): a real Mosquitto, the
gateway in process with a simulated rig (tests/support/commissioning_rig.py), the real guide
(`rodfeed commission --auto`) and `rodfeed dashboard` as processes of their own, and
headless Chromium. The page shows k of N and advances each time the rig reaches a
planned pose and the guide teaches it; the taught poses are drawn on the H × θ plot. A
dashboard started afterwards draws them too, from the state's ``teaching.poses`` alone
(it never saw a `taught` event); the state model's merge of those poses with the live
`taught` events is tested here without a browser."""

from __future__ import annotations

import asyncio
import json
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from compensation.teaching import parse_teaching_csv
from gateway.commissioning import guide
from gateway.dashboard.model import MAX_TAUGHT, Dashboard
from tests.support.broker import BrokerFactory
from tests.support.cli import rodfeed
from tests.support.commissioning_rig import (
    OPERATOR,
    commissioning_rig,
    guide_process,
    teaching_labels,
)
from tests.support.dashboard_browser import (
    browser,
    dashboard_config,
    dashboard_process,
)

if TYPE_CHECKING:
    from playwright.async_api import Page


RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"
STEPS = 4  # poses to watch being taught
TIP = re.compile(r"H (-?[\d.]+) mm · L (-?[\d.]+) mm · θ (-?[\d.]+)°(?: \((.+)\))?")


CIRCLES = "#plot-wrap circle.taught"


def taught_positions(path: Path) -> list[tuple[float, float, float]]:
    rows = parse_teaching_csv(path.read_text()).sensors.tolist()
    return [(h, l_, a) for h, l_, a in rows]


async def tips(page: Page) -> list[str]:
    return await page.locator(f"{CIRCLES} title").all_text_contents()


def drawn(tips: list[str]) -> list[tuple[tuple[float, float, float], str | None]]:
    """The plot's taught poses, from the circles' tooltips: (H, L, θ) and the label."""
    out = []
    for tip in tips:
        m = TIP.fullmatch(tip.strip())
        assert m is not None, tip
        out.append(((float(m[1]), float(m[2]), float(m[3])), m[4]))
    return out


def assert_drawn_as_taught(tips: list[str], taught: list[tuple[float, float, float]]) -> None:
    points = sorted(p for p, _ in drawn(tips))
    assert len(points) == len(taught), (points, taught)
    for got, want in zip(points, sorted(taught), strict=True):
        assert got == pytest.approx(want, abs=0.051), (points, taught)


def _state(model: Dashboard, poses: list[list[float]], rows: int | None = None) -> set[Any]:
    teaching = {"rows": len(poses) if rows is None else rows, "labels": [], "poses": poses}
    body = json.dumps({"state": "ready", "teaching": teaching}).encode()
    return model.apply(f"{BASE}/state", body, 1.0)


def _taught(model: Dashboard, seq: int, h: float, l_: float, a: float, label: str) -> None:
    sensors = {"height_mm": h, "translation_mm": l_, "angle_deg": a}
    body = {"event": "taught", "seq": seq, "time": "t", "sensors": sensors, "label": label}
    model.apply(f"{BASE}/events", json.dumps(body).encode(), 1.0)


def _points(model: Dashboard) -> list[tuple[float, float, float, str | None]]:
    taught = model.section(RIG, "taught", 1.0)
    return [
        (p["height_mm"], p["translation_mm"], p["angle_deg"], p.get("label"))
        for p in taught["points"]
    ]


def test_the_plot_draws_the_states_taught_poses_and_the_events_not_in_it_yet() -> None:
    model = Dashboard()
    # Started after the teaching: only the state knows the poses.
    assert (RIG, "taught") in _state(model, [[100.0, 20.0, -30.0], [200.0, 0.0, 45.5]])
    assert _points(model) == [(100.0, 20.0, -30.0, None), (200.0, 0.0, 45.5, None)]
    assert model.section(RIG, "taught", 1.0)["rows"] == 2
    assert (RIG, "taught") not in _state(model, [[100.0, 20.0, -30.0], [200.0, 0.0, 45.5]])
    # A pose taught now: drawn from its event, then from the state, once, with its label.
    _taught(model, 1, 150.0, -10.0, 12.25, "plan-x-3")
    _state(model, [[100.0, 20.0, -30.0], [200.0, 0.0, 45.5]])  # built before the append
    assert _points(model)[-1] == (150.0, -10.0, 12.25, "plan-x-3")
    _state(model, [[100.0, 20.0, -30.0], [200.0, 0.0, 45.5], [150.0, -10.0, 12.25]])
    _state(model, [[100.0, 20.0, -30.0], [200.0, 0.0, 45.5], [150.0, -10.0, 12.25]], rows=4)
    assert _points(model) == [
        (100.0, 20.0, -30.0, None),
        (200.0, 0.0, 45.5, None),
        (150.0, -10.0, 12.25, "plan-x-3"),
    ]
    # The file edited by hand: a pose no longer in it goes with the second state.
    _taught(model, 2, 10.0, 10.0, 10.0, "gone")
    _state(model, [[100.0, 20.0, -30.0]])
    assert [p[3] for p in _points(model)] == [None, "gone"]
    assert (RIG, "taught") in _state(model, [[100.0, 20.0, -30.0]])
    assert _points(model) == [(100.0, 20.0, -30.0, None)]
    _state(model, [[100.0, 20.0, -30.0], [1.0, 2.0, 3.0]])
    assert _points(model) == [(100.0, 20.0, -30.0, None), (1.0, 2.0, 3.0, None)]
    assert model.section(RIG, "taught", 1.0)["seen"] == 2


def test_the_states_poses_are_read_tolerantly_and_bounded() -> None:
    model = Dashboard()
    junk: list[Any] = [[1.0, 2.0], "x", [1.0, None, 2.0], [True, 1.0, 2.0], [1, 2, 3]]
    _state(model, junk)
    assert _points(model) == [(1.0, 2.0, 3.0, None)]
    _state(model, [[float(i), 0.0, 0.0] for i in range(MAX_TAUGHT + 10)])
    points = _points(model)
    assert len(points) == MAX_TAUGHT
    assert points[0][0] == 10.0
    # A gateway without the poses: the plot keeps what it had.
    model.apply(f"{BASE}/state", json.dumps({"teaching": {"rows": 3}}).encode(), 2.0)
    assert len(_points(model)) == MAX_TAUGHT


@pytest.mark.timeout(60)
async def test_the_page_follows_the_guide_through_a_commissioning_run(
    tmp_path: Path, broker_factory: BrokerFactory, chromium: str
) -> None:
    broker = broker_factory(credentials=OPERATOR)
    plan_path = tmp_path / "plan.csv"
    rodfeed("plan", "--budget", "12", "--out", plan_path)
    plan = guide.load_plan(plan_path.read_bytes(), str(plan_path), 5)
    n = len(plan.poses)
    teach_file = tmp_path / "state" / "teach.csv"
    first_dir, later_dir = tmp_path / "dashboard", tmp_path / "later"
    first_dir.mkdir()
    later_dir.mkdir()

    started = time.monotonic()
    from playwright.async_api import expect  # noqa: PLC0415

    expect.set_options(timeout=15_000)
    async with (
        dashboard_process(dashboard_config(first_dir, broker)) as url,
        browser(chromium) as launched,
        commissioning_rig(tmp_path, broker, plan, tmp_path / "model.json"),
    ):
        page = await launched.new_page(viewport={"width": 1600, "height": 1000})
        await page.goto(f"{url}#rig={RIG}")
        await expect(page.locator(f'.rig-btn[data-rig="{RIG}"]')).to_be_visible()
        await expect(page.locator("#guide")).to_contain_text("no commissioning")
        assert await page.locator(CIRCLES).count() == 0
        guide_run = guide_process(tmp_path / "rodfeed.toml", plan_path)
        try:
            for k in range(STEPS + 1):
                # k of N, and each pose the guide taught on the plot, with its label.
                await expect(page.locator("#guide-k")).to_have_text(f"{k} of {n}")
                await page.wait_for_function(
                    "k => document.querySelectorAll('#plot-wrap circle.taught').length >= k",
                    arg=k,
                )
                if k < STEPS:  # the next pose: the rig goes there, the guide shows it
                    nxt = plan.teach[k]
                    await expect(page.locator("#guide")).to_contain_text(nxt.label)
                await expect(page.locator("#taught-count")).to_contain_text(f"{k} of {n}")
        finally:
            guide_run.kill()
            guide_run.communicate(timeout=10)
        await asyncio.sleep(0.5)  # a teach it sent as it was killed
        taught = taught_positions(teach_file)
        labels = teaching_labels(teach_file)
        assert labels[:STEPS] == [p.label for p in plan.teach[:STEPS]]
        await expect(page.locator(CIRCLES)).to_have_count(len(taught))
        live = await tips(page)
        assert_drawn_as_taught(live, taught)
        assert sorted(label or "" for _, label in drawn(live)) == sorted(labels)

        # A dashboard that starts now saw no `taught` event: the state's poses.
        async with dashboard_process(dashboard_config(later_dir, broker)) as later_url:
            later = await launched.new_page(viewport={"width": 820, "height": 1180})
            await later.goto(f"{later_url}#rig={RIG}")
            await expect(later.locator(CIRCLES)).to_have_count(len(taught))
            await expect(later.locator("#taught-count")).to_contain_text(
                f"{len(taught)} in the teaching file"
            )
            assert_drawn_as_taught(await tips(later), taught)
    print(f"dashboard commissioning run: {time.monotonic() - started:.1f} s")
