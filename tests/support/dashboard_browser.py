"""The dashboard in a real browser: headless Chromium (Debian's ``chromium``) driven by
Playwright's async API, with no browser download (`executable_path`).

The fixture `chromium` gives the browser's path, or skips, except under ``CI=true``,
where a missing browser (or Playwright) fails: CI must not pass by skipping the page. A
test that asks for it is marked `browser` (tests/support/markers.py).
`dashboard_process` runs ``rodfeed dashboard`` as a process of its own on a free port
against a test broker (with the broker's credentials, if it has any) and yields its
URL (`dashboard_running`: its URL and pid); `browser` launches Chromium.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from tests.support.broker import Broker
from tests.support.cli import RODFEED

if TYPE_CHECKING:
    from playwright.async_api import Browser

CHROMIUM_PATHS = ("/usr/bin/chromium", "/usr/lib/chromium/chromium")


def _missing(reason: str) -> None:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason}; CI=true, so the browser tests must not be skipped")
    pytest.skip(reason)


def require_chromium() -> str:
    try:
        import playwright.async_api  # noqa: F401, PLC0415
    except ImportError:
        _missing("playwright is not installed (pip install -e '.[dev]')")
    found = shutil.which("chromium") or next((p for p in CHROMIUM_PATHS if Path(p).exists()), None)
    if found is None:
        _missing("chromium is not installed (apt-get install chromium)")
    assert found is not None
    return found


@pytest.fixture(scope="session")
def chromium() -> str:
    """The path of Debian's chromium, for `browser`."""
    return require_chromium()


def dashboard_config(
    tmp: Path, broker: Broker, *, password_hash: str = "", extra: str = ""
) -> Path:
    path = tmp / "dashboard.toml"
    commands = f'allow_commands = true\noperator_password_hash = "{password_hash}"\n'
    user = ""
    if broker.credentials is not None:
        user = 'username = "{}"\npassword = "{}"\n'.format(*broker.credentials)
    path.write_text(
        f"""[mqtt]
host = "{broker.host}"
port = {broker.port}
{user}reconnect_initial_ms = 100
reconnect_max_ms = 500
[dashboard]
port = 8080
{commands if password_hash else ""}
{extra}
"""
    )
    return path


@dataclass(frozen=True)
class Running:
    """A ``rodfeed dashboard`` process: the URL it printed, its pid."""

    url: str
    pid: int


@contextlib.asynccontextmanager
async def dashboard_process(config: Path) -> AsyncIterator[str]:
    """``rodfeed dashboard --port 0``; yields the URL it printed (its log goes to
    dashboard.log next to the configuration)."""
    async with dashboard_running(config) as running:
        yield running.url


@contextlib.asynccontextmanager
async def dashboard_running(
    config: Path, command: Sequence[str] = (RODFEED,)
) -> AsyncIterator[Running]:
    """As `dashboard_process`, yielding its pid too (what the fleet's CPU is read of);
    `command` is what runs ``dashboard …`` (a profiler's, for benchmarks/bench_fleet.py)."""
    log = (config.parent / "dashboard.log").open("wb")
    process = await asyncio.create_subprocess_exec(
        *command,
        "dashboard",
        "--config",
        str(config),
        "--port",
        "0",
        stdout=asyncio.subprocess.PIPE,
        stderr=log,
    )
    try:
        assert process.stdout is not None
        async with asyncio.timeout(30):
            line = await process.stdout.readline()
        if not line:
            await process.wait()
            error = (config.parent / "dashboard.log").read_text(errors="replace")
            raise AssertionError(f"rodfeed dashboard did not start: {error}")
        yield Running(str(json.loads(line)["dashboard"]), process.pid)
    finally:
        if process.returncode is None:
            process.terminate()
            try:
                async with asyncio.timeout(10):
                    await process.wait()
            except TimeoutError:
                process.kill()
                await process.wait()
        log.close()


@contextlib.asynccontextmanager
async def browser(executable: str) -> AsyncIterator[Browser]:
    from playwright.async_api import async_playwright  # noqa: PLC0415

    async with async_playwright() as playwright:
        launched = await playwright.chromium.launch(
            executable_path=executable, args=["--no-sandbox", "--disable-gpu"]
        )
        try:
            yield launched
        finally:
            await launched.close()
