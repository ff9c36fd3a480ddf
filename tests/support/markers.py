"""The markers of every test, given here by where it lives and what it uses, never by hand
(a plugin of tests/conftest.py; pyproject.toml registers them, --strict-markers holds).

    system    in tests/system/: the end-to-end suites across processes
    browser   asks for the `chromium` fixture: a real browser (tests/support/dashboard_browser.py)
    vcan      its CAN bus is a real SocketCAN vcan0 (VCAN0 of tests/support/can_buses.py)
    envelope  an invariant suite of the safety envelope (@envelope, tests/envelope/__init__.py)
    unit      none of those, and fast and pure: it starts no process, opens no socket,
              runs no whole gateway and fits no model (what `./dev unit` runs)

What a test starts is read from its code, not from running it: the test function, the
fixtures it asks for and every function or class of tests/ that they name, followed
down; a test that reaches one of `BEYOND_UNIT` is no unit test. So a helper that starts a
process makes every test that calls it, directly or through another helper or a fixture,
a test of more than a unit, with nothing to write on the test.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dis
import importlib
import inspect
import io
import multiprocessing
import os
import socket
import subprocess
import types
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any

import aiohttp
import aiohttp.test_utils
import asyncua
import pytest
from pytest_asyncio import is_async_test

import compensation.identification
import compensation.methods
import compensation.planning
import compensation.registry
import compensation.residual
from drivers.efort.fake_robot import FakeRobot, serve_fake_robot
from drivers.efort.mailbox import MailboxClient
from drivers.efort.status_client import StatusClient
from drivers.http import HttpEndpoint
from drivers.opcua.server import OpcUaServer
from gateway.service.refit import fit_apart
from gateway.service.root import Gateway
from tests.support.gateway_harness import running_system

TESTS = Path(__file__).resolve().parents[1]

# What makes a test more than a unit test. rodfeed's own code is not followed: what in it
# does one of these is named by the entry point the tests call.
BEYOND_UNIT: frozenset[Any] = frozenset(
    {
        # A process: the rodfeed command, a broker, a browser, a fit in a child process.
        subprocess.Popen,
        subprocess.run,
        subprocess.call,
        subprocess.check_call,
        subprocess.check_output,
        asyncio.create_subprocess_exec,
        asyncio.create_subprocess_shell,
        os.fork,
        os.posix_spawn,
        multiprocessing.get_context,
        multiprocessing.Process,
        concurrent.futures.ProcessPoolExecutor,
        fit_apart,
        # A socket, a server's or a client's, even on loopback.
        socket.socket,
        socket.create_connection,
        socket.create_server,
        asyncio.open_connection,
        asyncio.start_server,
        asyncio.open_unix_connection,
        asyncio.start_unix_server,
        aiohttp.ClientSession,
        aiohttp.test_utils.TestServer,
        aiohttp.test_utils.TestClient,
        HttpEndpoint,
        OpcUaServer,
        asyncua.Client,
        FakeRobot,
        serve_fake_robot,
        StatusClient,
        MailboxClient,
        # The whole gateway, its rig and its robot, in real time.
        Gateway,
        running_system,
        # A fit or a plan: a method's least squares, Gaussian process or plan search, a
        # second or more each (the numerical methods' own suites, not unit tests).
        compensation.registry.fit,
        compensation.registry.fit_method,
        compensation.identification.identify,
        compensation.residual.ResidualModel,
        compensation.planning.plan_poses,
    }
)


def _codes(code: types.CodeType) -> Iterator[types.CodeType]:
    """A code object and every one nested in it (its inner functions, lambdas, classes)."""
    yield code
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            yield from _codes(const)


def _named(function: Callable[..., Any]) -> Iterator[Any]:
    """Every global a function's code names, everything it imports inside itself, and
    every attribute it reads off a module (``subprocess.run``, ``os.path.join``)."""
    scope = getattr(function, "__globals__", {})
    local: dict[str, Any] = {}  # the names its code binds to what it imported
    for code in _codes(function.__code__):
        loaded: Any = None  # what the previous instruction put on the stack, if known
        imported: Any = None  # the module of the last IMPORT_NAME
        binding: Any = None  # what the next STORE binds: an import's module or name
        previous: Any = None
        for instruction in dis.get_instructions(code):
            op, name = instruction.opname, instruction.argval
            value: Any = None
            if op in {"LOAD_GLOBAL", "LOAD_NAME"}:
                value = scope.get(name)
            elif op in {"LOAD_FAST", "LOAD_DEREF"}:
                value = local.get(name)
            elif op in {"LOAD_ATTR", "LOAD_METHOD"} and isinstance(loaded, types.ModuleType):
                value = getattr(loaded, name, None)
            elif op == "IMPORT_NAME":
                imported = _module(name)
                # `import a.b` binds a; `from a.b import c` goes on with IMPORT_FROM.
                plain = previous is not None and previous.argval is None
                binding = _module(name.partition(".")[0]) if plain else imported
            elif op == "IMPORT_FROM":
                value = getattr(imported, name, None)
                if value is None and isinstance(imported, types.ModuleType):
                    value = _module(f"{imported.__name__}.{name}")
                binding = value
            elif op in {"STORE_FAST", "STORE_NAME", "STORE_DEREF"} and binding is not None:
                local[name] = binding
                binding = None
            if value is not None:
                yield value
            loaded, previous = value, instruction


def _module(name: str) -> types.ModuleType | None:
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def _ours(value: Any) -> bool:
    """A function or class of tests/: followed down."""
    module = getattr(value, "__module__", None) or ""
    return module == "tests" or module.startswith("tests.")


def _functions(value: Any) -> Iterator[Callable[..., Any]]:
    """The functions of a function or class of tests/ (a class: those of every class of
    tests/ it is made of)."""
    value = inspect.unwrap(value) if callable(value) else value
    if inspect.isclass(value):
        for cls in value.__mro__:
            if not _ours(cls):
                continue
            for member in vars(cls).values():
                inner = getattr(member, "__func__", member)  # classmethod, staticmethod
                inner = inner.fget if isinstance(inner, property) else inner
                if inspect.isfunction(inner):
                    yield inner
    elif inspect.isfunction(value):
        yield value


def _beyond(value: Any) -> bool:
    """One of `BEYOND_UNIT`, or a class of tests/ made of one (a `FakeRobot` of its own)."""
    try:
        if value in BEYOND_UNIT:
            return True
    except TypeError:  # unhashable
        return False
    return (
        inspect.isclass(value)
        and _ours(value)
        and any(base in BEYOND_UNIT for base in value.__mro__)
    )


# What each function was found to reach, kept over the whole collection: the helpers of
# tests/support are named by hundreds of tests.
_reach: dict[Callable[..., Any], bool] = {}


def _reaches(function: Callable[..., Any]) -> bool:
    """Whether a function of tests/ reaches one of `BEYOND_UNIT`, through the code it
    names (followed into tests/ only). A function met again while it is being read
    (recursion) counts as reaching nothing there; what else it names is read all the
    same."""
    if function in _reach:
        return _reach[function]
    _reach[function] = False
    found = False
    for value in _named(function):
        if _beyond(value) or (_ours(value) and any(map(_reaches, _functions(value)))):
            found = True
            break
    _reach[function] = found
    return found


def reaches_beyond_unit(roots: list[Callable[..., Any]]) -> bool:
    return any(_reaches(function) for root in roots for function in _functions(root))


def _fixture_functions(item: pytest.Item) -> list[Callable[..., Any]]:
    """The fixtures of tests/ a test asks for, directly or through other fixtures (not
    pytest's own, nor this module's guard)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return []
    functions = [fixture.func for defs in info.name2fixturedefs.values() for fixture in defs]
    return [f for f in functions if _ours(f) and f.__module__ != __name__]


def _under(item: pytest.Item, folder: str) -> bool:
    return (TESTS / folder) in Path(item.path).resolve().parents


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if _under(item, "system"):
            item.add_marker(pytest.mark.system)
        if "chromium" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.browser)
        if any(item.get_closest_marker(name) for name in ("system", "browser", "vcan", "envelope")):
            continue
        function = getattr(item, "function", None)
        roots = [function, *_fixture_functions(item)] if function is not None else []
        if not reaches_beyond_unit([root for root in roots if root is not None]):
            item.add_marker(pytest.mark.unit)


# --- a test that runs out of time: the stacks of its event loop's tasks --------------------


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """An async test that pytest-timeout stopped: where each task of its event loop waits
    (pytest-timeout's own dump shows only the main thread, in the loop's selector)."""
    report = yield
    timed_out = report.failed and "Timeout" in str(report.longrepr)
    if call.when == "call" and timed_out and is_async_test(item):
        report.sections.append(("asyncio tasks at the timeout", _task_stacks()))
    return report


def _task_stacks() -> str:
    # pytest-asyncio's runner made the test's loop the current one; it closes it at the
    # test's teardown, after this.
    loop = asyncio.get_event_loop_policy().get_event_loop()
    out = io.StringIO()
    for task in asyncio.all_tasks(loop):
        print(f"--- task {task.get_name()}", file=out)
        task.print_stack(file=out)
    return out.getvalue()


# --- a unit test stays one: no process, no socket ----------------------------------------


@pytest.fixture(autouse=True)
def _unit_starts_nothing(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """What `unit` promises, held while each unit test runs: a process started or a
    socket connected or bound fails it, naming what to add to `BEYOND_UNIT`."""
    if request.node.get_closest_marker("unit") is None:
        return
    popen, connect, bind = subprocess.Popen.__init__, socket.socket.connect, socket.socket.bind
    families = {socket.AF_INET, socket.AF_INET6, socket.AF_UNIX}

    def refuse(what: str) -> None:
        raise AssertionError(
            f"a unit test {what}: name what does it in BEYOND_UNIT (tests/support/markers.py)"
        )

    def no_process(self: subprocess.Popen[Any], *args: Any, **kwargs: Any) -> None:
        refuse(f"started a process ({args[0] if args else kwargs.get('args')!r})")
        popen(self, *args, **kwargs)

    def no_connect(self: socket.socket, address: Any) -> None:
        if self.family in families:
            refuse(f"connected a socket to {address!r}")
        connect(self, address)

    def no_bind(self: socket.socket, address: Any) -> None:
        if self.family in families:
            refuse(f"bound a socket to {address!r}")
        bind(self, address)

    monkeypatch.setattr(subprocess.Popen, "__init__", no_process)
    monkeypatch.setattr(socket.socket, "connect", no_connect)
    monkeypatch.setattr(socket.socket, "bind", no_bind)
