"""`rodfeed dashboard` (interfaces §12) served: the HTTP rules (read-only, login, CSRF,
limits, the event stream), the command line, and the page in a real browser against a
real Mosquitto and the gateway with a simulated rig (tests/dashboard_browser.py)."""

from __future__ import annotations

import asyncio
import math
import os
import subprocess
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from aiohttp.test_utils import TestClient, TestServer

from config.links import DashboardConfig
from drivers.can.frames import PlcCommand
from drivers.mqtt import MqttLink
from drivers.sim.faults import WaterDrift
from drivers.sim.motion import Hold, Motion, MoveTo
from gateway.dashboard import auth, words
from gateway.dashboard.model import Dashboard
from gateway.dashboard.server import COOKIE, CSRF_HEADER, DashboardServer, Hub
from tests.broker import Broker, Observer, broker, broker_factory
from tests.dashboard_browser import browser, dashboard_config, dashboard_process, require_chromium
from tests.gateway_harness import FEED_AT, System, run, running_system, wait_for
from tests.test_cli import RODFEED
from tests.test_dashboard import HASH, PASSWORD, guide

__all__ = ["broker", "broker_factory"]  # fixtures, re-exported for pytest

RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"
FAST = {"n": 2**4, "r": 8, "p": 1}  # a cheap hash for tests of the format, not the cost


class Sent:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str, dict[str, Any]]] = []

    async def __call__(self, rig: str, name: str, payload: dict[str, Any]) -> dict[str, Any]:
        self.calls.append((rig, name, payload))
        return {"id": payload["id"], "ok": True, "result": {}}


@asynccontextmanager
async def client(config: DashboardConfig, sent: Sent | None = None) -> AsyncIterator[TestClient]:
    model = Dashboard()
    model.apply(f"{BASE}/status", b"online", 0.0)
    server = DashboardServer(config, model, Hub(), sent or Sent())
    async with TestClient(TestServer(server.app())) as test_client:
        yield test_client


def http(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 30))


def test_read_only_serves_the_page_and_refuses_every_post() -> None:
    async def body() -> None:
        sent = Sent()
        async with client(DashboardConfig(), sent) as c:
            page = await c.get("/")
            assert page.status == 200
            assert "default-src 'self'" in page.headers["Content-Security-Policy"]
            assert page.headers["X-Frame-Options"] == "DENY"
            for name in ("dashboard.js", "dashboard.css"):
                assert (await c.get(f"/static/{name}")).status == 200
            assert (await c.get("/static/..%2Fserver.py")).status == 404
            assert (await c.get("/static/server.py")).status == 404
            session = await (await c.get("/api/session")).json()
            assert session == {"commands": False, "logged_in": False, "csrf": None}
            for path in ("/api/login", "/api/command/abort", "/api/logout", "/"):
                response = await c.post(path, json={"password": PASSWORD})
                assert response.status == 403, path
                assert "read-only" in (await response.json())["error"]
        assert sent.calls == []

    http(body())


def test_login_csrf_and_commands() -> None:
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    async def body() -> None:
        sent = Sent()
        async with client(config, sent) as c:
            wrong = await c.post("/api/login", json={"password": "guess"})
            assert wrong.status == 401
            assert (await c.post("/api/command/abort", json={"rig": RIG})).status == 401
            form = await c.post("/api/login", data={"password": PASSWORD})
            assert form.status == 415  # a cross-site form cannot send JSON
            good = await c.post("/api/login", json={"password": PASSWORD})
            assert good.status == 200
            csrf = (await good.json())["csrf"]
            cookie = good.headers["Set-Cookie"]
            assert f"{COOKIE}=" in cookie
            assert "HttpOnly" in cookie
            assert "SameSite=Strict" in cookie
            no_token = await c.post("/api/command/abort", json={"rig": RIG})
            assert no_token.status == 403
            headers = {CSRF_HEADER: csrf}
            bad = await c.post("/api/command/feed", json={"rig": RIG, "fields": {"rod": -1}},
                               headers=headers)  # fmt: skip
            assert bad.status == 400
            assert "rod" in (await bad.json())["error"]
            assert (
                await c.post("/api/command/zero", json={"rig": RIG}, headers=headers)
            ).status == 400
            ok = await c.post(
                "/api/command/feed", json={"rig": RIG, "fields": {"rod": 2}}, headers=headers
            )
            assert (await ok.json())["ok"] is True
            assert (await (await c.get("/api/session")).json())["logged_in"] is True
            assert (await c.post("/api/logout", json={}, headers=headers)).status == 200
            assert (
                await c.post("/api/command/abort", json={"rig": RIG}, headers=headers)
            ).status == 401
        assert [(rig, name, p["rod"]) for rig, name, p in sent.calls] == [(RIG, "feed", 2)]

    http(body())


def test_failed_logins_are_limited() -> None:
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    async def body() -> None:
        async with client(config) as c:
            for _ in range(auth.MAX_FAILURES):
                assert (await c.post("/api/login", json={"password": "x"})).status == 401
            limited = await c.post("/api/login", json={"password": PASSWORD})
            assert limited.status == 429
            assert int(limited.headers["Retry-After"]) > 0

    http(body())


def test_the_event_stream_sends_every_section_then_changes() -> None:
    async def body() -> None:
        model = Dashboard()
        hub = Hub()
        server = DashboardServer(DashboardConfig(), model, hub, Sent())
        async with TestClient(TestServer(server.app())) as c:
            response = await c.get(f"/events?rig={RIG}")
            assert response.headers["Content-Type"] == "text/event-stream"
            text = ""
            while "event: target" not in text:
                text += (await response.content.readany()).decode()
            assert "event: rigs\ndata: []" in text
            hub.changed(model.apply(f"{BASE}/status", b"online", 0.0))
            text = ""
            while "event: rigs" not in text:
                text += (await response.content.readany()).decode()
            assert '"status": "online"' in text
            response.close()

    http(body())


# -- the command line ----------------------------------------------------------------------


def test_hash_password_reads_stdin_and_prints_a_hash() -> None:
    done = subprocess.run(
        [RODFEED, "dashboard", "--hash-password"],
        input="s3cret pass\n",
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    stored = auth.parse_hash(done.stdout.strip())
    assert auth.check_password("s3cret pass", stored)
    empty = subprocess.run(
        [RODFEED, "dashboard", "--hash-password"],
        input="",
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert empty.returncode == 2
    assert empty.stderr.strip() == "rodfeed dashboard: the password is empty"


def test_commands_without_a_login_are_a_configuration_error(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[dashboard]\nallow_commands = true\n")
    done = subprocess.run(
        [RODFEED, "dashboard", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1
    assert "operator_password_hash" in done.stderr


def test_isfinite_guard() -> None:
    assert words.number(math.nan) == "?"
    assert words.number(1.25, 2) == "1.25"


# -- in a real browser ---------------------------------------------------------------------


def test_the_page_follows_a_live_rig(tmp_path: Path, model: Path, broker: Broker) -> None:
    """Sensor values change, a feed is placed, a refusal is said in words, the guide
    advances, an operator aborts, and the page lives through a broker restart."""
    chromium = require_chromium()
    config = dashboard_config(tmp_path, broker, password_hash=HASH)
    # Water in the lift's encoder: its value creeps for a few seconds (and stays).
    drift = WaterDrift("lift", start_s=0.0, rate_counts_per_s=150.0, end_s=6.0)

    async def body() -> None:
        from playwright.async_api import expect  # noqa: PLC0415

        expect.set_options(timeout=10_000)
        link = MqttLink(broker.mqtt_config(), RIG, backoff_initial_s=0.05, backoff_max_s=0.5)
        async with dashboard_process(config) as url, browser(chromium) as launched:
            page = await launched.new_page(viewport={"width": 1600, "height": 1000})
            await page.goto(url)
            await expect(page.locator("#rigs")).to_contain_text("no rig")
            async with running_system(
                tmp_path, model=model, mqtt=link, rig_faults=[drift]
            ) as system:
                rig = page.locator(f'.rig-btn[data-rig="{RIG}"]')
                await expect(rig).to_contain_text("ready")
                await expect(page.locator("#state-word")).to_have_text("ready")
                lift = page.locator('[data-sensor="lift"] .v')
                await expect(lift).not_to_have_text("—")
                first = await lift.text_content()
                await expect(lift).not_to_have_text(first or "")

                assert (await system.feed())[-1] == 0x02
                placed = page.locator('.feed[data-outcome="placed"]')
                await expect(placed).to_contain_text("feed #1 (rod 1)")

                await system.robot.set_faults(estop=True)
                await expect(page.locator("#robot")).to_contain_text("PRESSED")
                assert (await system.feed())[-1] == 0x83
                refused = page.locator('.feed[data-outcome="refused"] .why-text')
                await expect(refused).to_contain_text("the robot is not ready")
                await system.robot.clear_faults()

                with Observer(broker).connect() as observer:
                    topic = f"{BASE}/commissioning"
                    far = (FEED_AT[0] + 50.0, FEED_AT[1], FEED_AT[2])
                    moved = {"height_mm": -50.0, "translation_mm": 0.0, "angle_deg": 0.0}
                    observer.publish(topic, guide(0, 3, far, distance=moved), retain=True)
                    await expect(page.locator("#guide-k")).to_have_text("0 of 3")
                    await expect(page.locator("#guide-banner")).to_contain_text("move the rig")
                    near = {"height_mm": 0.2, "translation_mm": 0.0, "angle_deg": 0.01}
                    there = guide(1, 3, FEED_AT, distance=near, within_tolerance=True)
                    observer.publish(topic, there, retain=True)
                    await expect(page.locator("#guide-k")).to_have_text("1 of 3")
                    await expect(page.locator("#guide-banner")).to_contain_text("in position")

                await page.click("#login-open")
                await page.fill("#password", PASSWORD)
                await page.click("#login-submit")
                await expect(page.locator("#controls")).to_be_visible()
                await page.click("#cmd-abort")
                await expect(page.locator("#cmd-result")).to_contain_text("abort: done")
                assert system.events_of("abort")

                await asyncio.to_thread(broker.stop)
                await expect(page.locator("#broker")).to_contain_text("lost")
                await asyncio.to_thread(broker.start)
                await expect(page.locator("#broker")).to_contain_text("connected")
                await expect(rig).to_contain_text("ready")

    run(body(), 90.0)


# -- the screenshots of docs/ --------------------------------------------------------------

# A plan over the working range (H mm, L mm, θ °): the rig drives there, one after the
# other, and the gateway teaches each of the first TAUGHT.
PLAN = [
    (60.0, -300.0, -70.0),
    (160.0, -120.0, -42.0),
    (250.0, 80.0, -12.0),
    (350.0, 300.0, 18.0),
    (300.0, 0.0, 48.0),
    (190.0, -220.0, 72.0),
    (100.0, 220.0, 38.0),
    (40.0, 400.0, 8.0),
    (380.0, -400.0, -58.0),
    (220.0, 20.0, 62.0),
]
TAUGHT = 7
SCREENSHOTS = os.environ.get("DASHBOARD_SCREENSHOTS", "")


async def _at(system: System, pose: tuple[float, float, float], timeout_s: float = 10.0) -> None:
    def there() -> bool:
        readings = system.gateway.tracker.snapshot(time.monotonic()).readings
        values = [r.value for r in readings]
        return None not in values and all(
            abs(float(v) - p) < 0.5  # type: ignore[arg-type]
            for v, p in zip(values, pose, strict=True)
        )

    await wait_for(there, timeout_s, f"rig at {pose}")


@pytest.mark.skipif(not SCREENSHOTS, reason="set DASHBOARD_SCREENSHOTS=DIR to take them")
def test_screenshots(tmp_path: Path, model: Path, broker: Broker) -> None:
    """docs/dashboard-desktop.png and docs/dashboard-tablet.png, from a live run: the rig
    taught at a plan's poses, feeds placed and one refused, the guide half way."""
    chromium = require_chromium()
    out = Path(SCREENSHOTS)
    config = dashboard_config(tmp_path, broker, password_hash=HASH)
    segments: list[Hold | MoveTo] = [Hold(8.0)]
    for pose in PLAN[1:TAUGHT]:
        segments += [MoveTo(2.5, *pose), Hold(3.0)]
    motion = Motion(PLAN[0], [*segments, Hold(3600.0)])

    async def body() -> None:
        from playwright.async_api import expect  # noqa: PLC0415

        expect.set_options(timeout=15_000)
        link = MqttLink(broker.mqtt_config(), RIG)
        async with (
            dashboard_process(config) as url,
            browser(chromium) as launched,
            running_system(tmp_path, model=model, mqtt=link, motion=motion) as system,
        ):
            desktop = await launched.new_page(viewport={"width": 1600, "height": 1000})
            await desktop.goto(url)
            with Observer(broker).connect() as observer:
                topic = f"{BASE}/commissioning"
                for k, pose in enumerate(PLAN[:TAUGHT]):
                    await _at(system, pose)
                    await system.gateway.teach(label=f"plan-{k + 1}")
                    guide_pose = PLAN[k + 1]
                    observer.publish(topic, guide(k + 1, len(PLAN), guide_pose), retain=True)
                assert (await system.feed())[-1] == 0x02
                await system.robot.set_faults(estop=True)
                await expect(desktop.locator("#robot")).to_contain_text("PRESSED")
                assert (await system.feed())[-1] == 0x83
                await system.robot.clear_faults()
                await wait_for(lambda: system.gateway.links.status.connected, 5.0, "robot")
                await asyncio.sleep(0.5)
                assert (await system.feed(PlcCommand.FEED, rod=2))[-1] == 0x02
                here, nxt = PLAN[TAUGHT - 1], PLAN[TAUGHT]
                # The guide's distance: live minus planned, per axis.
                to_go = dict(
                    zip(
                        ("height_mm", "translation_mm", "angle_deg"),
                        (round(a - b, 2) for a, b in zip(here, nxt, strict=True)),
                        strict=True,
                    )
                )
                progress = guide(
                    TAUGHT,
                    len(PLAN),
                    nxt,
                    distance=to_go,
                    taught=TAUGHT,
                    to_teach=len(PLAN) - 2,
                    kept_back=2,
                    message=f"taught plan-3fa2c1d0-{TAUGHT}",
                )
                observer.publish(topic, progress, retain=True)
                await expect(desktop.locator("#guide-k")).to_have_text(f"{TAUGHT} of {len(PLAN)}")
                await desktop.click("#login-open")
                await desktop.fill("#password", PASSWORD)
                await desktop.click("#login-submit")
                await expect(desktop.locator("#controls")).to_be_visible()
                await asyncio.sleep(1.0)
                await desktop.screenshot(path=str(out / "dashboard-desktop.png"))
                tablet = await launched.new_page(viewport={"width": 820, "height": 1180})
                await tablet.goto(url)
                await expect(tablet.locator("#guide-k")).to_have_text(f"{TAUGHT} of {len(PLAN)}")
                await expect(tablet.locator('.feed[data-outcome="placed"]').first).to_be_visible()
                await asyncio.sleep(1.0)
                await tablet.screenshot(path=str(out / "dashboard-tablet.png"))

    run(body(), 120.0)
