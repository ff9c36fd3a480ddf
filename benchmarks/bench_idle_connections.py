"""Feed latency with a crowd of idle connections on `/metrics`, under systemd's file limit.

    .venv/bin/python benchmarks/bench_idle_connections.py [--connections N] [--cycles C]

The gateway runs against the fake robot and the simulated rig on loopback (as in
benchmarks/bench_gateway.py), with `/metrics` on and the process's file limit lowered to
1024 (systemd's default soft limit, `ulimit -n 1024`). A child process then opens N
(default 1000) idle TCP connections to `/metrics` and holds them (once: the finding's
crowd; then again, opening a new one for each the gateway closes, as an attacker
would); once they are up the PLC asks for C feeds, one after the other. Printed, for the
run without the crowd and the two with it:

* request frame to mailbox write (the cycle's own record): median, p99, max;
* file descriptors of the gateway's process (most seen, sampled every 50 ms);
* bytes the gateway logged (every record, formatted, tracebacks included);
* watchdog pings that reached a notify socket (WATCHDOG_USEC 3 s: one a second), and
  scrapes of `/metrics` answered, one a second.

Prints figures; asserts nothing. Runs in the tree it is in (copy it into another
worktree for that tree's figure).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation.teaching import format_teaching_csv
from drivers.can.plc_frames import PlcCommand
from gateway.shared import fitting
from tests.support.broker import free_port
from tests.support.gateway_harness import finished, running_system
from tests.support.rig import make_teaching, rigid_error, shipped_rig

SYSTEMD_NOFILE = 1024

# The crowd, in a process of its own (its descriptors are not the gateway's): N sockets,
# each connected without waiting, each replaced when the gateway closes it.
CROWD = textwrap.dedent("""
    import resource, selectors, signal, socket, sys, time
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    port, n, again = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "1"
    sel = selectors.DefaultSelector()  # connected, held: readable when closed
    connecting = selectors.DefaultSelector()
    def open_one(into):
        s = socket.socket()
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", port))
        into.register(s, selectors.EVENT_WRITE if into is connecting else selectors.EVENT_READ)
    # In batches the listener can take (its backlog): a handshake beyond a full backlog
    # waits for the kernel's retry, seconds later. Up once each is connected or failed.
    connected = 0
    for start in range(0, n, 16):
        batch = min(16, n - start)
        for _ in range(batch):
            open_one(connecting)
        pending, deadline = batch, time.monotonic() + 1.0
        while pending and time.monotonic() < deadline:
            for key, _ in connecting.select(0.1):
                s = key.fileobj
                connecting.unregister(s)
                pending -= 1
                if s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0:
                    connected += 1
                    sel.register(s, selectors.EVENT_READ)
                else:
                    s.close()
        for key in list(connecting.get_map().values()):
            connecting.unregister(key.fileobj)
            sel.register(key.fileobj, selectors.EVENT_READ)
        time.sleep(0.05)
    print("up", connected, flush=True)
    reopened = 0
    def said(*_):
        print(reopened, flush=True)
        sys.exit(0)
    signal.signal(signal.SIGTERM, said)
    while True:
        for key, _ in sel.select(0.05):
            s = key.fileobj
            try:
                data = s.recv(1)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:
                sel.unregister(s)
                s.close()
                if again:
                    open_one(sel)
                    reopened += 1
        time.sleep(0.01)
""")


@dataclass
class Figures:
    latencies_ms: list[float] = field(default_factory=list)
    max_fds: int = 0
    log_bytes: int = 0
    warning_bytes: int = 0
    pings: int = 0
    scrapes: int = 0
    scrapes_failed: int = 0
    seconds: float = 0.0
    reconnects: int = 0
    connected: int = 0
    outcomes: dict[int, int] = field(default_factory=dict)


class _Bytes(logging.Handler):
    """Counts what the gateway's log would write (records formatted, tracebacks in)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.count = 0
        self.warnings = 0
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):
            size = len(self.format(record).encode()) + 1
            self.count += size
            if record.levelno >= logging.WARNING:
                self.warnings += size


def _fds() -> int:
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return SYSTEMD_NOFILE  # not even one to list them with: at the limit


def _scrape(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2) as r:
            return r.status == 200 and b"rodfeed_state" in r.read()
    except OSError:
        return False


async def _run(tmp: Path, model: Path, crowd: int, again: bool, cycles: int) -> Figures:
    figures = Figures()
    port = free_port()
    extra = f"[metrics]\nenabled = true\nport = {port}\n"
    notify = tmp / "notify"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(notify))
    receiver.setblocking(False)
    os.environ["NOTIFY_SOCKET"] = str(notify)
    os.environ["WATCHDOG_USEC"] = "3000000"
    counter = _Bytes()
    root = logging.getLogger()
    root.addHandler(counter)
    root.setLevel(logging.INFO)
    child: subprocess.Popen[str] | None = None
    try:
        async with running_system(tmp, model=model, extra_config=extra) as system:
            system.gateway.config = system.gateway.config.model_copy(
                update={
                    "robot": system.gateway.config.robot.model_copy(update={"poll_period_ms": 1.0})
                }
            )
            if crowd:
                child = subprocess.Popen(
                    [sys.executable, "-c", CROWD, str(port), str(crowd), "1" if again else "0"],
                    stdout=subprocess.PIPE,
                    text=True,
                )
                assert child.stdout is not None
                up = await asyncio.to_thread(child.stdout.readline)
                figures.connected = int(up.split()[1])
                await asyncio.sleep(1.0)
            stop = asyncio.Event()
            counter.count = counter.warnings = 0
            with contextlib.suppress(OSError):
                while True:
                    receiver.recv(4096)

            async def watch() -> None:
                while not stop.is_set():
                    figures.max_fds = max(figures.max_fds, _fds())
                    with contextlib.suppress(OSError):
                        while True:
                            if b"WATCHDOG=1" in receiver.recv(4096):
                                figures.pings += 1
                    await asyncio.sleep(0.05)

            async def scrape() -> None:
                while not stop.is_set():
                    ok = await asyncio.to_thread(_scrape, port)
                    figures.scrapes += ok
                    figures.scrapes_failed += not ok
                    await asyncio.sleep(1.0)

            tasks = [asyncio.create_task(watch()), asyncio.create_task(scrape())]
            started = time.monotonic()
            before = len(system.gateway.latencies_s)
            for i in range(cycles):
                seq = (i + 1) % 256
                system.forget(seq)
                await system.request(PlcCommand.FEED, rod=i, sequence=seq)
                try:
                    answers = await system.wait_answer(seq, finished, timeout_s=10.0)
                except AssertionError:
                    answers = [-1]
                figures.outcomes[answers[-1]] = figures.outcomes.get(answers[-1], 0) + 1
            # At least a few seconds of the crowd, for the pings and the log.
            while time.monotonic() - started < 8.0:
                await asyncio.sleep(0.1)
            figures.seconds = time.monotonic() - started
            stop.set()
            for task in tasks:
                task.cancel()
            figures.latencies_ms = [v * 1e3 for v in list(system.gateway.latencies_s)[before:]]
            figures.log_bytes = counter.count
            figures.warning_bytes = counter.warnings
    finally:
        if child is not None:
            child.terminate()
            out, _ = child.communicate(timeout=10)
            with contextlib.suppress(ValueError, IndexError):
                figures.reconnects = int(out.split()[-1])
        root.removeHandler(counter)
        receiver.close()
        notify.unlink(missing_ok=True)
    return figures


def _line(name: str, f: Figures) -> str:
    ms = sorted(f.latencies_ms)
    answered = ", ".join(
        f"{n} {'unanswered' if code < 0 else f'0x{code:02x}'}"
        for code, n in sorted(f.outcomes.items())
    )
    if ms:
        p99 = ms[int(0.99 * (len(ms) - 1))]
        latency = (
            f"request -> mailbox write median {statistics.median(ms):.2f} ms, "
            f"p99 {p99:.2f} ms, max {ms[-1]:.2f} ms"
        )
    else:
        latency = "no target written"
    return (
        f"{name}: {len(f.latencies_ms)} feeds written ({answered}); {latency}; "
        f"fds at most {f.max_fds}; log {f.log_bytes} bytes in {f.seconds:.0f} s "
        f"({f.warning_bytes} at WARNING or above); "
        f"watchdog pings {f.pings} ({f.pings / f.seconds:.2f}/s, 1/s expected); "
        f"scrapes answered {f.scrapes} of {f.scrapes + f.scrapes_failed}; "
        f"the crowd connected {f.connected}, then reconnected {f.reconnects} times"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--connections", type=int, default=1000)
    parser.add_argument("--finding", type=int, default=1100, help="the finding's crowd")
    parser.add_argument("--cycles", type=int, default=300)
    args = parser.parse_args()
    _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(SYSTEMD_NOFILE, hard), hard))
    config, chain, grid = shipped_rig()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        teach = tmp / "teach.csv"
        teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
        model = tmp / "model.json"
        fitting.fit(config, teach, model, "paper")
        runs = {
            "no crowd": (0, False),
            f"{args.connections} idle, opened once": (args.connections, False),
            f"{args.finding} idle, opened once": (args.finding, False),
            f"{args.finding} idle, each one closed opened again": (args.finding, True),
        }
        figures = {}
        for i, (name, (crowd, again)) in enumerate(runs.items()):
            (tmp / str(i)).mkdir()
            figures[name] = asyncio.run(_run(tmp / str(i), model, crowd, again, args.cycles))
    print(f"file limit {SYSTEMD_NOFILE} (soft), idle connections on /metrics")
    for name, f in figures.items():
        print(_line(name, f))


if __name__ == "__main__":
    main()
