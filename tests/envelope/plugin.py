"""The envelope suites' pytest hooks (loaded by tests/conftest.py): `--long` and
`--long-seconds`, and the count of generated examples per suite, added up over the
pytest-xdist workers and printed at the end of the run (tests/envelope/__init__.py says
what the suites are)."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Generator
from typing import Any

import pytest

_examples: dict[str, int] = {}
_rounds: dict[str, int] = {}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--long",
        action="store_true",
        help="run every envelope suite again and again until --long-seconds are spent",
    )
    parser.addoption(
        "--long-seconds",
        type=float,
        default=3600.0,
        help="the whole time of a --long run, shared by the envelope suites (default 3600)",
    )


def _counting(name: str, inner: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(inner)
    def counted(*args: Any, **kwargs: Any) -> Any:
        _examples[name] = _examples.get(name, 0) + 1
        return inner(*args, **kwargs)

    return counted


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    wrapped: set[int] = set()
    for item in items:
        function = getattr(item, "obj", None)
        handle = getattr(function, "hypothesis", None)
        if item.get_closest_marker("envelope") is None or handle is None:
            continue
        if id(function) not in wrapped:
            wrapped.add(id(function))
            handle.inner_test = _counting(item.nodeid.split("[")[0], handle.inner_test)
    config.stash[_ENVELOPE_ITEMS] = sum(
        1 for item in items if item.get_closest_marker("envelope") is not None
    )
    if config.getoption("--long"):
        # A --long item runs round after round for its share of the time: the per-test
        # timeout (pytest-timeout, the whole call) must cover its share and a last
        # round (found by the long run: two suites ended as "Timeout (>120.0s)").
        share_s = config.getoption("--long-seconds") / max(1, config.stash[_ENVELOPE_ITEMS])
        for item in items:
            if item.get_closest_marker("envelope") is not None:
                item.add_marker(pytest.mark.timeout(share_s + LONG_ROUND_MARGIN_S))


_ENVELOPE_ITEMS = pytest.StashKey[int]()
# The longest one round of an envelope suite may take beyond its share in a --long run.
LONG_ROUND_MARGIN_S = 600.0


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    result = yield
    config = item.config
    if item.get_closest_marker("envelope") is None:
        return result
    name = item.nodeid.split("[")[0]
    _rounds[name] = _rounds.get(name, 0) + 1
    if config.getoption("--long"):
        share_s = config.getoption("--long-seconds") / max(1, config.stash[_ENVELOPE_ITEMS])
        deadline = time.monotonic() + share_s
        while time.monotonic() < deadline:
            item.runtest()
            _rounds[name] += 1
    return result


def pytest_sessionfinish(session: pytest.Session) -> None:
    # Under pytest-xdist each worker counts its own: hand the counts to the controller.
    output = getattr(session.config, "workeroutput", None)
    if output is not None:
        output["envelope_examples"] = dict(_examples)
        output["envelope_rounds"] = dict(_rounds)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: Any, error: object) -> None:
    """pytest-xdist's controller: add up what a worker counted."""
    output = getattr(node, "workeroutput", {})
    for counts, theirs in ((_examples, "envelope_examples"), (_rounds, "envelope_rounds")):
        for name, n in output.get(theirs, {}).items():
            counts[name] = counts.get(name, 0) + n


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not _examples:
        return
    terminalreporter.section("safety envelope: generated examples per suite")
    for name in sorted(_examples):
        terminalreporter.write_line(
            f"{_examples[name]:>9} examples  {_rounds.get(name, 0):>5} rounds  {name}"
        )
    terminalreporter.write_line(f"{sum(_examples.values()):>9} examples in all")
