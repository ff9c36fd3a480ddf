"""`rodfeed dashboard` (interfaces §12) served: the HTTP rules (read-only, login, CSRF,
limits, the event stream), the command line, and the page in a real browser against a
real Mosquitto and the gateway with a simulated rig (tests/support/dashboard_browser.py)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import ssl
import subprocess
import time
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any
from urllib.parse import quote

import aiohttp
import pytest
from aiohttp.test_utils import TestClient, TestServer
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from compensation.kinematics import Chain
from config.links import DashboardConfig
from drivers.can.plc_frames import PlcCommand
from drivers.efort.telegram import Pose
from drivers.mqtt import MqttLink
from drivers.sim.faults import WaterDrift
from drivers.sim.motion import Hold, Motion, MoveTo
from gateway.dashboard import auth, words
from gateway.dashboard.model import Dashboard
from gateway.dashboard.server import COOKIE, CSRF_HEADER, DashboardServer, Hub
from tests.support.broker import Broker, Observer, free_port
from tests.support.certs import CertificateAuthority
from tests.support.cli import RODFEED
from tests.support.dashboard import HASH, PASSWORD, guide
from tests.support.dashboard_browser import (
    browser,
    dashboard_config,
    dashboard_process,
)
from tests.support.gateway_harness import FEED_AT, System, running_system, wait_for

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
    """The application on a real socket, and a client that sends what the page sends
    (its own Origin on a POST, as a browser does)."""
    model = Dashboard()
    model.apply(f"{BASE}/status", b"online", 0.0)
    server = DashboardServer(config, model, Hub(), sent or Sent())
    async with TestClient(TestServer(server.app())) as test_client:
        test_client.session.headers["Origin"] = origin(test_client)
        yield test_client


def origin(test_client: TestClient) -> str:
    return str(test_client.make_url("/")).rstrip("/")


@pytest.mark.timeout(30)
async def test_read_only_serves_the_page_and_refuses_every_post() -> None:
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


@pytest.mark.timeout(30)
async def test_login_csrf_and_commands() -> None:
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    sent = Sent()
    async with client(config, sent) as c:
        wrong = await c.post("/api/login", json={"password": "guess"})
        assert wrong.status == 401
        assert (await c.post("/api/command/teach", json={"rig": RIG})).status == 401
        form = await c.post("/api/login", data={"password": PASSWORD})
        assert form.status == 415  # a cross-site form cannot send JSON
        good = await c.post("/api/login", json={"password": PASSWORD})
        assert good.status == 200
        csrf = (await good.json())["csrf"]
        cookie = good.headers["Set-Cookie"]
        assert f"{COOKIE}=" in cookie
        assert "HttpOnly" in cookie
        assert "SameSite=Strict" in cookie
        no_token = await c.post("/api/command/teach", json={"rig": RIG})
        assert no_token.status == 403
        headers = {CSRF_HEADER: csrf}
        bad = await c.post("/api/command/feed", json={"rig": RIG, "fields": {"rod": -1}},
                           headers=headers)  # fmt: skip
        assert bad.status == 400
        assert "rod" in (await bad.json())["error"]
        assert (await c.post("/api/command/zero", json={"rig": RIG}, headers=headers)).status == 400
        ok = await c.post(
            "/api/command/feed", json={"rig": RIG, "fields": {"rod": 2}}, headers=headers
        )
        assert (await ok.json())["ok"] is True
        assert (await (await c.get("/api/session")).json())["logged_in"] is True
        assert (await c.post("/api/logout", json={}, headers=headers)).status == 200
        assert (
            await c.post("/api/command/teach", json={"rig": RIG}, headers=headers)
        ).status == 401
    assert [(rig, name, p["rod"]) for rig, name, p in sent.calls] == [(RIG, "feed", 2)]


@pytest.mark.timeout(30)
async def test_failed_logins_are_limited() -> None:
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    async with client(config) as c:
        for _ in range(auth.MAX_FAILURES):
            assert (await c.post("/api/login", json={"password": "x"})).status == 401
        limited = await c.post("/api/login", json={"password": PASSWORD})
        assert limited.status == 429
        assert int(limited.headers["Retry-After"]) > 0


@pytest.mark.timeout(30)
async def test_the_event_stream_sends_every_section_then_changes() -> None:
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
        while "event: rig-updates" not in text:
            text += (await response.content.readany()).decode()
        assert '"status": "online"' in text
        response.close()


async def test_the_list_of_rigs_is_sent_whole_once_then_only_what_changed() -> None:
    model = Dashboard()
    hub = Hub()
    server = DashboardServer(DashboardConfig(), model, hub, Sent())
    for i in range(50):
        model.apply(f"rodfeed/rig-{i:02d}/status", b"online", 0.0)
    async with TestClient(TestServer(server.app())) as c:
        response = await c.get("/events?rig=rig-07")
        sent = await _read_events(response, "target")
        whole = [json.loads(data) for name, data in sent if name == "rigs"]
        assert [len(w) for w in whole] == [50]
        state = json.dumps({"state": "feeding", "why": []}).encode()
        hub.changed(model.apply("rodfeed/rig-31/state", state, 0.5))
        hub.changed(model.apply("rodfeed/rig-32/status", b"offline", 0.5))
        sent = await _read_events(response, "rig-updates")
        assert not [name for name, _ in sent if name == "rigs"]
        updates = [json.loads(data) for name, data in sent if name == "rig-updates"]
        assert [[(r["rig"], r["status"], r["state"]) for r in u] for u in updates] == [
            [("rig-31", "online", "feeding"), ("rig-32", "offline", None)]
        ]
        response.close()


async def _read_events(response: aiohttp.ClientResponse, until: str) -> list[tuple[str, str]]:
    """The (event, data) pairs of a stream up to and with the first `until` event."""
    text = ""
    async with asyncio.timeout(10):
        while f"event: {until}\n" not in text or not text.endswith("\n\n"):
            text += (await response.content.readany()).decode()
    out = []
    for block in text.strip().split("\n\n"):
        lines = dict(line.split(": ", 1) for line in block.split("\n") if ": " in line)
        if "event" in lines:
            out.append((lines["event"], lines.get("data", "")))
    return out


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


@pytest.mark.parametrize(
    ("lines", "said"),
    [
        ('cert_file = "{tmp}/none.pem"\nkey_file = "{tmp}/none.key"\n', "no such file"),
        ('cert_file = "{tmp}/bad.pem"\nkey_file = "{tmp}/bad.pem"\n', "cannot be used"),
        ('cert_file = "{tmp}/bad.pem"\n', "give both or neither"),
        ('allowed_hosts = ["https://rig-pc"]\n', "not a host name"),
    ],
)
def test_an_unusable_certificate_or_host_is_a_configuration_error(
    tmp_path: Path, lines: str, said: str
) -> None:
    (tmp_path / "bad.pem").write_text("not a certificate\n")
    path = tmp_path / "rig.toml"
    path.write_text("[dashboard]\n" + lines.format(tmp=tmp_path))
    done = subprocess.run(
        [RODFEED, "dashboard", "--config", str(path), "--port", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert said in done.stderr


def test_isfinite_guard() -> None:
    assert words.number(math.nan) == "?"
    assert words.number(1.25, 2) == "1.25"


# -- in a real browser ---------------------------------------------------------------------


@pytest.mark.timeout(90)
async def test_the_page_follows_a_live_rig(
    tmp_path: Path, model: Path, broker: Broker, chromium: str
) -> None:
    """Sensor values change, a feed is placed, a refusal is said in words, the guide
    advances, an operator aborts, and the page lives through a broker restart."""
    config = dashboard_config(tmp_path, broker, password_hash=HASH)
    # Water in the lift's encoder: its value creeps for a few seconds (and stays).
    drift = WaterDrift("lift", start_s=0.0, rate_counts_per_s=150.0, end_s=6.0)

    from playwright.async_api import expect  # noqa: PLC0415

    expect.set_options(timeout=10_000)
    link = MqttLink(broker.mqtt_config(), RIG, backoff_initial_s=0.05, backoff_max_s=0.5)
    async with dashboard_process(config) as url, browser(chromium) as launched:
        page = await launched.new_page(viewport={"width": 1600, "height": 1000})
        await page.goto(url)
        await expect(page.locator("#rigs")).to_contain_text("no rig")
        async with running_system(tmp_path, model=model, mqtt=link, rig_faults=[drift]) as system:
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


async def _robot_at_the_rod(system: System, pose: tuple[float, float, float]) -> None:
    """The robot jogged to the rod where the rig stands (a teach takes only a pose near
    the theoretical one: `[teaching] max_deviation_mm`), and its telegram saying so."""
    target = Pose(*Chain.from_config(system.gateway.config.rig).poses(*pose).tolist())
    system.robot.pose = target
    status = system.gateway.links.status

    def seen() -> bool:
        latest = status.latest
        return latest is not None and abs(latest.pose.x_mm - target.x_mm) < 0.01

    await wait_for(seen, 5.0, "the robot's telegram at the rod")


@pytest.mark.timeout(120)
@pytest.mark.skipif(not SCREENSHOTS, reason="set DASHBOARD_SCREENSHOTS=DIR to take them")
async def test_screenshots(tmp_path: Path, model: Path, broker: Broker, chromium: str) -> None:
    """docs/dashboard-desktop.png and docs/dashboard-tablet.png, from a live run: the rig
    taught at a plan's poses, feeds placed and one refused, the guide half way."""
    out = Path(SCREENSHOTS)
    config = dashboard_config(tmp_path, broker, password_hash=HASH)
    segments: list[Hold | MoveTo] = [Hold(8.0)]
    for pose in PLAN[1:TAUGHT]:
        segments += [MoveTo(2.5, *pose), Hold(3.0)]
    motion = Motion(PLAN[0], [*segments, Hold(3600.0)])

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
                await _robot_at_the_rod(system, pose)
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


# -- the boundaries: logins, hosts, origins, streams, paths, TLS ----------------------------


def _from(address: str, origin_header: str) -> aiohttp.ClientSession:
    """A client on another loopback address (127.0.0.2, …): another client address for
    the server's per-address limits."""
    connector = aiohttp.TCPConnector(local_addr=(address, 0))
    return aiohttp.ClientSession(connector=connector, headers={"Origin": origin_header})


@pytest.mark.timeout(30)
async def test_sixty_logins_at_once_from_one_address_are_five_hashes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each attempt is counted before its hash is computed: attempts that come together
    are no more than those that come one after the other."""
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)
    hashed: list[str] = []
    check = auth.check_password

    def counted(password: str, stored: auth.PasswordHash) -> bool:
        hashed.append(password)
        time.sleep(0.05)  # as long as a real check (n = 2**14): the sixty overlap
        return check(password, stored)

    monkeypatch.setattr(auth, "check_password", counted)

    async with client(config) as c:
        tries = [c.post("/api/login", json={"password": f"guess {i}"}) for i in range(60)]
        statuses = sorted(r.status for r in await asyncio.gather(*tries))
    assert len(hashed) == auth.MAX_FAILURES
    assert statuses == [401] * auth.MAX_FAILURES + [429] * (60 - auth.MAX_FAILURES)


@pytest.mark.timeout(30)
async def test_wrong_logins_from_other_addresses_never_lock_out_the_operator() -> None:
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    async with client(config) as c:
        url = c.make_url("/api/login")
        for i in range(2, 8):  # six addresses, five wrong passwords each
            async with _from(f"127.0.0.{i}", origin(c)) as other:
                for _ in range(auth.MAX_FAILURES):
                    wrong = await other.post(url, json={"password": "guess"})
                    assert wrong.status == 401
                assert (await other.post(url, json={"password": "guess"})).status == 429
        good = await c.post("/api/login", json={"password": PASSWORD})
        assert good.status == 200, await good.text()


@pytest.mark.timeout(30)
async def test_abort_is_never_behind_a_login_or_a_lockout_but_never_from_another_site() -> None:
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    sent = Sent()
    async with client(config, sent) as c:
        for _ in range(auth.MAX_FAILURES):
            await c.post("/api/login", json={"password": "guess"})
        locked = await c.post("/api/login", json={"password": PASSWORD})
        assert locked.status == 429
        abort = await c.post("/api/command/abort", json={"rig": RIG})
        assert abort.status == 200, await abort.text()
        assert (await abort.json())["ok"] is True
        # What moves the robot still needs the operator.
        assert (await c.post("/api/command/feed", json={"rig": RIG})).status == 401
        # Another site's page, or no page at all, cannot abort.
        for headers in ({"Origin": "http://evil.example"}, {"Origin": "null"}):
            other = await c.post("/api/command/abort", json={"rig": RIG}, headers=headers)
            assert other.status == 403, headers
        form = await c.post("/api/command/abort", data={"rig": RIG})
        assert form.status == 415
    assert [(rig, name) for rig, name, _ in sent.calls] == [(RIG, "abort")]


@pytest.mark.timeout(30)
async def test_a_page_under_another_name_can_neither_read_nor_post() -> None:
    """DNS rebinding: a page whose name now points at the dashboard sends its own name
    in Host; and a page on another site sends its own Origin."""
    config = DashboardConfig(allow_commands=True, operator_password_hash=HASH)

    async with client(config) as c:
        rebound = {"Host": "rebind.evil.example:8080"}
        for path in ("/", "/events?rig=x", "/api/session", "/static/dashboard.js"):
            response = await c.get(path, headers=rebound)
            assert response.status == 421, path
            assert "allowed_hosts" in (await response.json())["error"]
        posted = await c.post(
            "/api/login",
            json={"password": PASSWORD},
            headers={**rebound, "Origin": "http://rebind.evil.example:8080"},
        )
        assert posted.status == 421
        assert (await c.get("/", headers={"Host": ""})).status == 421
        for foreign in ("http://evil.example", "https://127.0.0.1", "null", ""):
            response = await c.post(
                "/api/login", json={"password": PASSWORD}, headers={"Origin": foreign}
            )
            assert response.status == 403, foreign
            assert "Origin" in (await response.json())["error"]
        port = c.make_url("/").port
        for name in ("localhost", f"localhost:{port}", "127.0.0.1", f"[::1]:{port}"):
            assert (await c.get("/", headers={"Host": name})).status == 200, name
        assert (await c.post("/api/login", json={"password": PASSWORD})).status == 200
    listed = DashboardConfig(allowed_hosts=("rig-pc.control.example",))

    async with client(listed) as c:
        assert (await c.get("/", headers={"Host": "rig-pc.control.example:80"})).status == 200
        assert (await c.get("/", headers={"Host": "localhost"})).status == 421


@pytest.mark.timeout(30)
async def test_one_address_cannot_take_every_event_stream() -> None:
    model = Dashboard()
    hub = Hub()
    server = DashboardServer(DashboardConfig(), model, hub, Sent())
    async with TestClient(TestServer(server.app())) as c:
        opened = [await c.get(f"/events?rig={RIG}") for _ in range(64)]
        try:
            async with _from("127.0.0.2", origin(c)) as other:
                response = await other.get(c.make_url("/events"))
                assert response.status == 200
                assert response.headers["Content-Type"] == "text/event-stream"
                response.close()
            mine = [r for r in opened if r.status == 200]
            assert len(mine) == DashboardConfig().max_streams_per_address
            refused = [r for r in opened if r.status != 200]
            assert {r.status for r in refused} == {429}
            assert "close a tab" in (await refused[0].json())["error"]
        finally:
            for response in opened:
                response.close()


async def test_a_closed_page_frees_its_place_while_nothing_changes() -> None:
    model = Dashboard()
    hub = Hub()
    server = DashboardServer(DashboardConfig(), model, hub, Sent())
    places = DashboardConfig().max_streams_per_address
    async with TestClient(TestServer(server.app())) as c:
        for _reload in range(3):  # a quiet rig's page reloaded, again and again
            opened = [await c.get(f"/events?rig={RIG}") for _ in range(places)]
            assert [r.status for r in opened] == [200] * places
            for response in opened:
                response.close()
            await wait_for(lambda: not hub.streams, 5.0, "the closed pages' places freed")


async def test_a_rigs_live_sensors_are_read_while_a_page_shows_it(broker: Broker) -> None:
    from gateway.dashboard.mqtt_side import BrokerWatch  # noqa: PLC0415

    model = Dashboard()
    watch = BrokerWatch(broker.mqtt_config(reconnect_initial_ms=50), model, lambda _c: None)
    task = asyncio.create_task(watch.run())

    def sensors_time(rig: str) -> str | None:
        section = model.section(rig, "sensors", 0.0) or [{}]
        time_text: str | None = section[0].get("time")
        return time_text

    def state(time_text: str) -> bytes:
        lift = {"value_mm": 150.0, "count": 3000, "age_ms": 1, "health": "ok"}
        return json.dumps(
            {"state": "ready", "why": [], "time": time_text, "sensors": {"lift": lift}}
        ).encode()

    def live(time_text: str) -> bytes:
        lift = {"value_mm": 151.0, "count": 3010, "age_ms": 1, "health": "ok"}
        return json.dumps({"time": time_text, "lift": lift}).encode()

    async def live_arrives(rig: str, n: int) -> bool:
        """Publish a live reading of `rig`, then a state of the other rig as a barrier:
        whether the reading came before the barrier did."""
        other = "rig-b" if rig == "rig-a" else "rig-a"
        observer.publish(f"rodfeed/{rig}/sensors", live(f"live-{n}"))
        observer.publish(f"rodfeed/{other}/state", state(f"barrier-{n}"), retain=True)
        await wait_for(
            lambda: (model.section(other, "state", 0.0) or {}).get("time") == f"barrier-{n}"
        )
        return sensors_time(rig) == f"live-{n}"

    async def until(arrives: bool, rig: str, start: int) -> int:
        for n in range(start, start + 50):
            if await live_arrives(rig, n) is arrives:
                return n + 1
            await asyncio.sleep(0.1)
        raise AssertionError(f"live sensors of {rig} still {'not ' if arrives else ''}read")

    observer = Observer(broker).connect()
    try:
        await wait_for(lambda: model.broker["connected"], 5.0, "connected")
        for rig in ("rig-a", "rig-b"):
            observer.publish(f"rodfeed/{rig}/state", state("state-0"), retain=True)
        await wait_for(lambda: sensors_time("rig-b") == "state-0", 5.0, "states")
        # No page shows either: their sensors are the states'.
        assert not await live_arrives("rig-a", 0)
        watch.follow("rig-a")
        n = await until(True, "rig-a", 1)
        assert not await live_arrives("rig-b", n)
        # A page's rig is a topic level, never a wildcard.
        for name in ("+", "#", "rig/+", ""):
            watch.follow(name)
        assert watch.followed == {"rig-a": 1}
        assert not await live_arrives("rig-b", n + 1)
        # Over a broker restart the followed rig is subscribed again.
        observer.close()
        broker.restart()
        observer = Observer(broker).connect()
        await wait_for(lambda: watch.connections == 2, 10.0, "connected again")
        n = await until(True, "rig-a", n + 2)
        # Its last page closed: its live sensors are no longer read.
        watch.unfollow("rig-a")
        await until(False, "rig-a", n)
    finally:
        observer.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@pytest.mark.timeout(90)
async def test_a_stream_whose_browser_reads_nothing_is_dropped() -> None:
    # model_copy: a knob of the test, set without the schema (the shipped default is 10 s).
    config = DashboardConfig().model_copy(update={"stream_send_timeout_s": 1.0})

    model = Dashboard()
    hub = Hub()
    server = DashboardServer(config, model, hub, Sent())
    model.apply(f"{BASE}/status", b"online", 0.0)
    async with TestServer(server.app()) as test_server:
        sock = socket.socket()
        # A small window: the server's buffers fill quickly.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        await loop.sock_connect(sock, ("127.0.0.1", test_server.port))
        request = f"GET /events?rig={RIG} HTTP/1.1\r\nHost: 127.0.0.1:{test_server.port}\r\n\r\n"
        await loop.sock_sendall(sock, request.encode())
        await wait_for(lambda: len(hub.streams) == 1, 5.0, "the stream")
        try:
            deadline = time.monotonic() + 15.0
            i = 0
            while hub.streams and time.monotonic() < deadline:
                i += 1
                why = [f"reason {i}-{k} " + "x" * 200 for k in range(400)]
                state = {"state": "degraded", "why": why}
                hub.changed(model.apply(f"{BASE}/state", json.dumps(state).encode(), 1.0))
                await asyncio.sleep(0.05)
            assert not hub.streams, "a stream nobody reads still holds its place"
        finally:
            sock.close()


class Served:
    def __init__(self, port: int, log: Path) -> None:
        self.port = port
        self.log = log


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """`rodfeed dashboard` as a process (a broker that is not there: retried), with
    commands on, for requests the tests write byte by byte."""
    tmp = tmp_path_factory.mktemp("served")
    config = tmp / "dashboard.toml"
    config.write_text(
        f'[mqtt]\nhost = "127.0.0.1"\nport = {free_port()}\n'
        f'[dashboard]\nallow_commands = true\noperator_password_hash = "{HASH}"\n'
    )
    log = tmp / "dashboard.log"
    with log.open("wb") as err:
        process = subprocess.Popen(
            [RODFEED, "dashboard", "--config", str(config), "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=err,
        )
    try:
        assert process.stdout is not None
        line = process.stdout.readline()
        assert line, log.read_text()
        port = int(str(json.loads(line)["dashboard"]).rstrip("/").rsplit(":", 1)[1])
        yield Served(port, log)
    finally:
        process.terminate()
        process.wait(timeout=10)


def _raw(port: int, request: bytes) -> tuple[int, bytes]:
    """The status of one request sent as bytes, and what came with it in the first
    moments (an event stream never ends)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        answer = b""
        while b"\r\n\r\n" not in answer and (chunk := sock.recv(65536)):
            answer += chunk
        sock.settimeout(0.2)
        with contextlib.suppress(TimeoutError):
            while chunk := sock.recv(65536):
                answer += chunk
    status_line = answer.split(b"\r\n", 1)[0].split()
    return int(status_line[1]), answer


PATH_PREFIXES = ("/", "/static/", "/api/", "/api/command/", "/events?rig=", "/api/session?")


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    method=st.sampled_from(["GET", "HEAD", "POST", "PUT", "DELETE", "OPTIONS"]),
    prefix=st.sampled_from(PATH_PREFIXES),
    text=st.text(max_size=40),
    raw=st.binary(max_size=12).filter(lambda b: b"\r" not in b and b"\n" not in b),
    safe=st.sampled_from(["/", "/%", "/%?=&.", ""]),
)
@example(method="GET", prefix="/static/", text="\x00", raw=b"", safe="/")
@example(method="GET", prefix="/static/", text="dashboard.js\x00", raw=b"", safe="/")
@example(method="GET", prefix="/static/", text="", raw=b"%", safe="/")
@example(method="GET", prefix="/", text="..", raw=b"/..%2f", safe="/")
def test_no_path_is_a_server_error(
    served: Served, method: str, prefix: str, text: str, raw: bytes, safe: str
) -> None:
    """Any request target, encoded or not, well-formed or not: an answer below 500 and no
    traceback, in the answer or in the dashboard's log."""
    target = prefix.encode() + quote(text, safe=safe).encode() + raw
    request = (
        method.encode()
        + b" "
        + target
        + f" HTTP/1.1\r\nHost: 127.0.0.1:{served.port}\r\nConnection: close\r\n"
        f"Origin: http://127.0.0.1:{served.port}\r\nContent-Type: application/json\r\n"
        "Content-Length: 2\r\n\r\n{}".encode()
    )
    before = served.log.stat().st_size
    status, answer = _raw(served.port, request)
    assert 200 <= status < 500, (target, answer[:300])
    assert b"Traceback" not in answer
    with served.log.open("rb") as log:
        log.seek(before)
        said = log.read().decode(errors="replace")
    assert "Traceback" not in said, said
    assert "ERROR" not in said, said


def _https_config(tmp_path: Path, extra: str = "") -> tuple[Path, CertificateAuthority]:
    ca = CertificateAuthority.create(tmp_path / "ca", "dashboard CA")
    leaf = ca.issue("dashboard", hosts=("127.0.0.1", "localhost"))
    path = tmp_path / "dashboard.toml"
    path.write_text(
        f'[mqtt]\nhost = "127.0.0.1"\nport = {free_port()}\n'
        f'[dashboard]\nallow_commands = true\noperator_password_hash = "{HASH}"\n'
        f'cert_file = "{leaf.cert}"\nkey_file = "{leaf.key}"\n{extra}'
    )
    return path, ca


@pytest.mark.timeout(60)
async def test_https_serves_the_page_and_a_secure_cookie(tmp_path: Path) -> None:
    config, ca = _https_config(tmp_path)

    async with dashboard_process(config) as url:
        assert url.startswith("https://127.0.0.1:"), url
        page_origin = url.rstrip("/")
        trust = ssl.create_default_context(cafile=str(ca.cert))
        port = int(page_origin.rsplit(":", 1)[1])
        # Connections that never start TLS are connections too: no more are held than
        # the limit from one address, and a real client still gets through.
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(40)]
        try:
            async with aiohttp.ClientSession(headers={"Origin": page_origin}) as s:
                page = await s.get(url, ssl=trust)
                assert page.status == 200
                assert "default-src 'self'" in page.headers["Content-Security-Policy"]
                login = await s.post(f"{url}api/login", json={"password": PASSWORD}, ssl=trust)
                assert login.status == 200, await login.text()
                cookie = login.headers["Set-Cookie"]
                assert f"{COOKIE}=" in cookie
                assert "Secure" in cookie
                assert "HttpOnly" in cookie
                abort = await s.post(f"{url}api/command/abort", json={"rig": RIG}, ssl=trust)
                assert abort.status == 200
            await asyncio.sleep(0.5)  # beyond their grace (drivers.http.GRACE_S)
            closed = sum(_closed(sock) for sock in idle)
            assert closed >= len(idle) - DashboardConfig().max_connections_per_address
        finally:
            for sock in idle:
                sock.close()
        # Plain HTTP on the HTTPS port gets no page.
        async with aiohttp.ClientSession() as plain:
            with pytest.raises(aiohttp.ClientError):
                await plain.get(url.replace("https://", "http://"))


def _closed(sock: socket.socket) -> bool:
    """Whether the server has closed `sock` (without waiting)."""
    sock.setblocking(False)
    try:
        return sock.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


# -- in a real browser: HTTPS, and what is old or unreadable ---------------------------------

BROWSER_SHOTS = os.environ.get("DASHBOARD_BOUNDARY_SHOTS", "")


@pytest.mark.timeout(90)
async def test_the_page_over_https_logs_in_with_a_secure_cookie_and_aborts_without(
    tmp_path: Path, broker: Broker, chromium: str
) -> None:
    config, _ca = _https_config(tmp_path)
    config.write_text(
        config.read_text().replace(
            f'[mqtt]\nhost = "127.0.0.1"\nport = {_port_of(config)}\n',
            f'[mqtt]\nhost = "{broker.host}"\nport = {broker.port}\n',
        )
    )

    from playwright.async_api import expect  # noqa: PLC0415

    expect.set_options(timeout=10_000)
    with Observer(broker).connect() as observer:
        observer.publish(f"{BASE}/status", "online", retain=True)

        async def live_state() -> None:
            # As a gateway does, every period: a state said once goes "unknown" on the
            # page a few periods later, and a loaded machine's browser can be slower.
            while True:
                observer.publish(f"{BASE}/state", json.dumps(STATE_READY), retain=True)
                await asyncio.sleep(0.2)

        publisher = asyncio.create_task(live_state())
        async with dashboard_process(config) as url, browser(chromium) as launched:
            assert url.startswith("https://")
            # The test's own CA is not the browser's: its errors are ignored, and the
            # page is still a secure context (a Secure cookie is kept).
            context = await launched.new_context(ignore_https_errors=True)
            page = await context.new_page()
            await page.goto(url)
            await expect(page.locator("#state-word")).to_have_text("ready")
            # Abort is there before any login; what moves the robot is not.
            await expect(page.locator("#cmd-abort")).to_be_visible()
            await expect(page.locator("#cmd-feed")).to_be_hidden()
            await page.click("#cmd-abort")
            await expect(page.locator("#cmd-result")).to_contain_text("abort:")
            await page.click("#login-open")
            await page.fill("#password", PASSWORD)
            await page.click("#login-submit")
            await expect(page.locator("#cmd-feed")).to_be_visible()
            [cookie] = [c for c in await context.cookies() if c["name"] == COOKIE]
            assert cookie["secure"] is True
            assert cookie["httpOnly"] is True
            assert cookie["sameSite"] == "Strict"
            await context.close()
        publisher.cancel()


def _port_of(config: Path) -> int:
    return int(config.read_text().split("port = ", 1)[1].split("\n", 1)[0])


STATE_READY = {
    "state": "ready",
    "why": [],
    "time": "2026-05-01T10:00:00.000+00:00",
    "robot": {"connected": True, "mode": "remote", "servo": True, "estop": False, "alarm": False},
    "sensors": {
        "lift": {"value_mm": 150.0, "age_ms": 3.0, "health": "ok"},
        "translation": {"value_mm": 20.0, "age_ms": 3.0, "health": "ok"},
        "angle": {"value_deg": 12.5, "age_ms": 3.0, "health": "ok"},
    },
}


@pytest.mark.timeout(90)
async def test_the_page_says_a_state_it_cannot_read_and_a_rig_gone_silent(
    tmp_path: Path, broker: Broker, chromium: str
) -> None:
    """A state over the page's limit (the rig in fault, e-stop pressed) is said on the
    page, with its time, and the last readable one (ready, e-stop clear) is no longer
    shown as now; a rig whose state stops coming goes to "unknown" on its own."""
    # The gateways' state period, as the dashboard reads it: stale after 3 × 0.2 + 2 s.
    config = dashboard_config(tmp_path, broker, extra="[service]\nstate_period_ms = 200\n")
    shots = Path(BROWSER_SHOTS) if BROWSER_SHOTS else tmp_path

    from playwright.async_api import expect  # noqa: PLC0415

    expect.set_options(timeout=10_000)
    with Observer(broker).connect() as observer:
        observer.publish(f"{BASE}/status", "online", retain=True)
        async with dashboard_process(config) as url, browser(chromium) as launched:
            page = await launched.new_page(viewport={"width": 1600, "height": 1000})
            await page.goto(f"{url}#rig={RIG}")
            observer.publish(f"{BASE}/state", json.dumps(STATE_READY), retain=True)
            await expect(page.locator("#state-word")).to_have_text("ready")
            await expect(page.locator("#robot")).to_contain_text("clear")
            lift = page.locator('[data-sensor="lift"] .v')
            await expect(lift).to_have_text("150.0")

            fault = {
                **STATE_READY,
                "state": "fault",
                "why": ["e-stop pressed"] + ["label " + "x" * 1000] * 300,
                "robot": {**STATE_READY["robot"], "estop": True},
            }
            too_large = json.dumps(fault)
            assert len(too_large) > 256 * 1024
            observer.publish(f"{BASE}/state", too_large, retain=True)
            why = page.locator("#why")
            await expect(why).to_contain_text(f"state of rig {RIG} too large (")
            await expect(why).to_contain_text(" since ")
            await expect(page.locator("#state-word")).to_have_text("state unknown")
            await expect(page.locator("#robot")).not_to_contain_text("clear")
            await expect(page.locator("#robot")).to_contain_text("unknown")
            rig = page.locator(f'.rig-btn[data-rig="{RIG}"]')
            await expect(rig).to_contain_text("state unreadable")
            await page.screenshot(path=str(shots / "dashboard-state-too-large.png"))

            # A readable state again, then silence.
            observer.publish(f"{BASE}/state", json.dumps(STATE_READY), retain=True)
            await expect(page.locator("#state-word")).to_have_text("ready")
            await expect(why).to_contain_text(f"no state from rig {RIG} for ")
            await expect(page.locator("#state-word")).to_have_text("state unknown")
            await expect(lift).to_have_text("—")
            await expect(page.locator('[data-sensor="lift"] .age')).to_contain_text("no value for")
            await expect(rig).to_contain_text("no news")
            await page.screenshot(path=str(shots / "dashboard-rig-silent.png"))
