"""Gateway latency and idle CPU, against the fake robot on loopback.

    .venv/bin/python benchmarks/bench_gateway.py [--cycles N] [--idle-s S] [--sparkplug]
        [--opcua] [--opcua-reads-per-s R] [--both]

1. Latency from the PLC's request frame (as the gateway receives it) to the
   mailbox write of the target, over N feed cycles: median and 99th percentile,
   from the cycle's own record and from a scrape of `/metrics`
   (`rodfeed_feed_latency_seconds`, quantiles interpolated in the buckets as
   Prometheus' histogram_quantile does).
2. CPU use at idle with the three encoders at their 20 ms cycle: the process's
   CPU time over S seconds with the gateway running, minus the same without it
   (the simulated rig and the fake robot share the process).

3. With `--sparkplug`: the latency of 1. again with `[sparkplug]` on, against a real
   Mosquitto with a Sparkplug host subscribed to ``spBv1.0/#`` (its NDATA decoded), beside
   the figures with it off; and the idle CPU with it on.
4. With `--opcua`: the latency of 1. again with `[opcua]` on and an OPC UA client in a
   process of its own (benchmarks/opcua_client.py) subscribed to every variable of the
   rig at 50 ms, with `--opcua-reads-per-s` also reading all of them that often (as far
   as the server's request pacing lets it); beside the figures with it off.
5. With `--both`: the latency of 1. with `[sparkplug]` and `[opcua]` on together, the
   host and the client of 3. and 4. subscribed to everything.

Prints figures; asserts nothing. Aim: p99 under 5 ms (a quarter of a 20 ms cycle);
idle CPU a few percent of one core; the Sparkplug and OPC UA faces changing neither much.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import statistics
import sys
import tempfile
import time
import urllib.request
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation.teaching import format_teaching_csv
from config import load_config
from drivers.can.bus import PythonCanPort
from drivers.can.plc_frames import PlcCommand
from drivers.efort.fake_robot import FakeRobot
from drivers.sim.live import run_live
from drivers.sim.motion import Hold, Motion
from drivers.sim.sensors import SensorTruth
from drivers.sim.traffic import SimulatedRig
from gateway.shared import fitting
from tests.support.broker import Broker, free_port
from tests.support.gateway_harness import (
    FEED_AT,
    finished,
    running_system,
    wait_for,
    write_config,
)
from tests.support.rig import make_teaching, rigid_error, shipped_rig
from tests.support.sparkplug_host import SparkplugHost

Buckets = list[tuple[float, float]]  # (upper bound s, cumulative count)


def scrape_buckets(port: int) -> Buckets:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        text = response.read().decode()
    return sorted(
        (float(s.labels["le"]), s.value)
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == "rodfeed_feed_latency_seconds_bucket"
    )


def histogram_quantile(q: float, buckets: Buckets) -> float:
    """Prometheus' estimate: linear within the bucket the rank falls in."""
    total = buckets[-1][1]
    rank = q * total
    lower_s, below = 0.0, 0.0
    for upper_s, count in buckets:
        if count >= rank:
            if upper_s == float("inf"):
                return lower_s
            return lower_s + (upper_s - lower_s) * (rank - below) / max(count - below, 1e-12)
        lower_s, below = upper_s, count
    return lower_s


def sparkplug_section(broker: Broker) -> str:
    return (
        f'[sparkplug]\nenabled = true\nhost = "{broker.host}"\nport = {broker.port}\n'
        "reconnect_initial_ms = 50\nreconnect_max_ms = 200\n"
    )


@contextlib.asynccontextmanager
async def opcua_client(system: Any, reads_per_s: float, got: dict[str, Any]) -> AsyncIterator[None]:
    """benchmarks/opcua_client.py against the gateway's server, in a process of its own,
    subscribed before the cycles begin; what it got goes into `got`."""
    await wait_for(lambda: system.gateway.opcua_url is not None, 30.0, "the OPC UA server")
    client = await asyncio.create_subprocess_exec(
        sys.executable,
        str(Path(__file__).with_name("opcua_client.py")),
        str(system.gateway.opcua_url),
        "--reads-per-s",
        str(reads_per_s),
        stdout=asyncio.subprocess.PIPE,
    )
    assert client.stdout is not None
    got.update(json.loads(await client.stdout.readline()))
    try:
        yield
    finally:
        client.terminate()
        got.update(json.loads(await client.stdout.readline()))
        await client.wait()


async def latency(
    tmp: Path, model: Path, cycles: int, more: str = "", opcua: dict[str, Any] | None = None
) -> tuple[list[float], Buckets]:
    port = free_port()
    extra = f"[metrics]\nenabled = true\nport = {port}\n{more}"
    async with running_system(tmp, model=model, extra_config=extra) as system:
        watcher = (
            contextlib.nullcontext()
            if opcua is None
            else opcua_client(system, opcua["reads_per_s"], opcua)
        )
        async with watcher:
            found = await _cycles(system, cycles, port)
    return found


async def _cycles(system: Any, cycles: int, port: int) -> tuple[list[float], Buckets]:
    system.gateway.config = system.gateway.config.model_copy(
        update={"robot": system.gateway.config.robot.model_copy(update={"poll_period_ms": 1.0})}
    )
    for i in range(cycles):
        # A new rod each time: the sequence wraps at 256, and the same sequence with
        # the same command and rod inside the window is a retransmission.
        seq = (i + 1) % 256
        system.forget(seq)
        await system.request(PlcCommand.FEED, rod=i, sequence=seq)
        await system.wait_answer(seq, finished, timeout_s=10.0)
    buckets = await asyncio.to_thread(scrape_buckets, port)
    return list(system.gateway.latencies_s), buckets


async def cpu_over(
    tmp: Path, model: Path, seconds: float, with_gateway: bool, more: str = ""
) -> float:
    if with_gateway:
        # The shipped status period (50 ms), not the tests' faster one.
        async with running_system(tmp, model=model, status_period_ms=50.0, extra_config=more):
            start = time.process_time()
            await asyncio.sleep(seconds)
            return time.process_time() - start
    async with FakeRobot() as robot:
        config = load_config(
            write_config(tmp, robot, interface="virtual", channel="bench-idle", model=model),
            environ={},
        )
        rig = SimulatedRig.from_config(
            config,
            Motion(FEED_AT, [Hold(3600.0)]),
            sensors=SensorTruth.exact(config.sensors),
            heartbeat_period_s=0.2,
        )
        port = PythonCanPort(config.can)
        async with port:
            task = asyncio.create_task(run_live(rig, port))
            await asyncio.sleep(0.5)
            # Nobody starts the nodes here: start them as the gateway would.
            from drivers.can.canopen_frames import encode_nmt_start  # noqa: PLC0415

            await port.send(encode_nmt_start(0))
            start = time.process_time()
            await asyncio.sleep(seconds)
            used = time.process_time() - start
            task.cancel()
            return used


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--idle-s", type=float, default=10.0)
    parser.add_argument(
        "--sparkplug", action="store_true", help="also with [sparkplug] on and a host subscribed"
    )
    parser.add_argument(
        "--opcua", action="store_true", help="also with [opcua] on and a client subscribed"
    )
    parser.add_argument("--opcua-reads-per-s", type=float, default=0.0)
    parser.add_argument(
        "--both",
        action="store_true",
        help="also with [sparkplug] and [opcua] on together, a host and a client subscribed",
    )
    args = parser.parse_args()
    config, chain, grid = shipped_rig()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        teach = tmp / "teach.csv"
        teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
        model = tmp / "model.json"
        fitting.fit(config, teach, model, "paper")
        for sub in ("a", "b", "c", "d", "e", "f", "g"):
            (tmp / sub).mkdir()
        lat, buckets = asyncio.run(latency(tmp / "a", model, args.cycles))
        base = asyncio.run(cpu_over(tmp / "b", model, args.idle_s, with_gateway=False))
        full = asyncio.run(cpu_over(tmp / "c", model, args.idle_s, with_gateway=True))
        if args.sparkplug:
            sparkplug(tmp, model, args, base=base, full=full, off=lat)
        if args.opcua:
            opcua(tmp, model, args, off=lat)
        if args.both:
            both(tmp, model, args, off=lat)
    report(args, lat, buckets, base, full)


def both(tmp: Path, model: Path, args: argparse.Namespace, *, off: list[float]) -> None:
    """Sparkplug and OPC UA on in one gateway: a Sparkplug host and an OPC UA client
    subscribed to everything, against both off."""
    got: dict[str, Any] = {"reads_per_s": args.opcua_reads_per_s}
    broker = Broker(tmp / "broker-both")
    broker.start()
    try:
        with SparkplugHost(broker, node=load_config(environ={}).rig_id) as host:
            section = sparkplug_section(broker) + f"[opcua]\nenabled = true\nport = {free_port()}\n"
            on, _ = asyncio.run(latency(tmp / "g", model, args.cycles, section, opcua=got))
            data = len(host.seen("NDATA"))
    finally:
        broker.kill()
    ms = sorted(v * 1e3 for v in on)
    print(
        f"both: the Sparkplug host saw {data} NDATA; the OPC UA client "
        f"{got.get('notifications', 0)} notifications of {got['variables']} variables"
    )
    print(
        f"request frame -> mailbox write, sparkplug and opcua on: median "
        f"{statistics.median(ms):.2f} ms, p99 {p99_ms(on):.2f} ms, max {ms[-1]:.2f} ms "
        f"(both off: median {statistics.median(v * 1e3 for v in off):.2f} ms, "
        f"p99 {p99_ms(off):.2f} ms, max {max(off) * 1e3:.2f} ms)"
    )


def opcua(tmp: Path, model: Path, args: argparse.Namespace, *, off: list[float]) -> None:
    got: dict[str, Any] = {"reads_per_s": args.opcua_reads_per_s}
    section = f"[opcua]\nenabled = true\nport = {free_port()}\n"
    on, _ = asyncio.run(latency(tmp / "f", model, args.cycles, section, opcua=got))
    ms = sorted(v * 1e3 for v in on)
    print(
        f"opcua: a client process subscribed to all {got['variables']} variables at 50 ms "
        f"(asked to read them all {args.opcua_reads_per_s:g} times/s) got "
        f"{got.get('notifications', 0)} notifications and made {got.get('reads', 0)} reads"
    )
    print(
        f"request frame -> mailbox write, opcua on: median {statistics.median(ms):.2f} ms, "
        f"p99 {p99_ms(on):.2f} ms, max {ms[-1]:.2f} ms (off: p99 {p99_ms(off):.2f} ms, "
        f"max {max(off) * 1e3:.2f} ms)"
    )


def p99_ms(latencies_s: list[float]) -> float:
    ms = sorted(v * 1e3 for v in latencies_s)
    return ms[int(0.99 * (len(ms) - 1))]


def sparkplug(
    tmp: Path, model: Path, args: argparse.Namespace, *, base: float, full: float, off: list[float]
) -> None:
    broker = Broker(tmp / "broker")
    broker.start()
    try:
        with SparkplugHost(broker, node=load_config(environ={}).rig_id) as host:
            on, _ = asyncio.run(latency(tmp / "d", model, args.cycles, sparkplug_section(broker)))
            cpu = asyncio.run(
                cpu_over(tmp / "e", model, args.idle_s, True, sparkplug_section(broker))
            )
            births, data = len(host.seen("NBIRTH")), len(host.seen("NDATA"))
    finally:
        broker.kill()
    ms = sorted(v * 1e3 for v in on)
    print(f"sparkplug: the host saw {births} NBIRTH and {data} NDATA")
    print(
        f"request frame -> mailbox write, sparkplug on: median {statistics.median(ms):.2f} ms, "
        f"p99 {p99_ms(on):.2f} ms, max {ms[-1]:.2f} ms (off: p99 {p99_ms(off):.2f} ms)"
    )
    print(
        f"gateway idle CPU, sparkplug on: {100 * (cpu - base) / args.idle_s:.1f} % of one core "
        f"(off: {100 * (full - base) / args.idle_s:.1f} %)"
    )


def report(
    args: argparse.Namespace, lat: list[float], buckets: Buckets, base: float, full: float
) -> None:
    ms = sorted(v * 1e3 for v in lat)
    print(f"feed cycles: {len(ms)}")
    print(
        f"request frame -> mailbox write: median {statistics.median(ms):.2f} ms, "
        f"p99 {ms[int(0.99 * (len(ms) - 1))]:.2f} ms, max {ms[-1]:.2f} ms"
    )
    print(
        f"scraped rodfeed_feed_latency_seconds ({buckets[-1][1]:.0f} observations): "
        f"median ~{histogram_quantile(0.5, buckets) * 1e3:.2f} ms, "
        f"p99 ~{histogram_quantile(0.99, buckets) * 1e3:.2f} ms"
    )
    print(
        f"CPU over {args.idle_s:g} s: rig + fake robot {base:.2f} s, with the gateway {full:.2f} s"
    )
    print(f"gateway idle CPU: {100 * (full - base) / args.idle_s:.1f} % of one core")


if __name__ == "__main__":
    main()
