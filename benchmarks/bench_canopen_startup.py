"""SDO start-up time per node: identify, configure, read back (interfaces §9).

    .venv/bin/python benchmarks/bench_canopen_startup.py [--bus B ...] [--startups N]

The gateway's `CanopenMaster` identifies each encoder node N times, as it does at each
boot-up: it reads 0x1000 and 0x1018 subs 1-4, writes the heartbeat time 0x1017 and the
TPDO1 event timer 0x1800 sub 5 and reads both back (7 SDO uploads, 2 downloads). The
figure is the report's `duration_s`, which the `device-identified` event carries as
`startup_ms`. Two ways: each node alone, and the three at once (as at the gateway's
start, one worker thread per node).

The nodes are the simulated rig's CANopen slaves (drivers/sim/canopen_nodes.py): in
this process on `virtual` (the only way it can be), in a `rodfeed sim-rig` process on
`udp_multicast` (the cross-process bus of a machine without CAN) and `socketcan`
(vcan0). Buses by default: every one this machine has. vcan0 exists here only inside
user-mode Linux; there, run this script as the init of the kernel that
tests/uml/run-vcan-tests.sh boots, or on a machine with CAN (`modprobe vcan`).

Prints median and max per node and bus; asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from config import RodfeedConfig, load_config
from config.links import CanConfig
from drivers.can import CanError
from drivers.can.bus import PythonCanPort
from drivers.can.devices import Identify
from drivers.can.master import CanopenMaster
from drivers.can.vcan import vcan_available
from drivers.sim.live import run_live
from drivers.sim.motion import Hold, Motion
from drivers.sim.traffic import SimulatedRig

SERIALS = {"lift": 1001, "translation": 1002, "angle": 1003}
SDO_RESPONSE_IDS = range(0x581, 0x600)
BOOT_WAIT_S = 0.5  # the nodes boot and are pre-operational, answering SDO


def _config(directory: Path, interface: str, channel: str) -> tuple[RodfeedConfig, Path]:
    sensors = "".join(
        f"[sensors.{name}]\nserial_number = {serial}\nheartbeat_ms = 100\n"
        for name, serial in SERIALS.items()
    )
    path = directory / f"{interface}.toml"
    path.write_text(f'[can]\ninterface = "{interface}"\nchannel = "{channel}"\n{sensors}')
    return load_config(path, environ={}), path


@asynccontextmanager
async def _nodes(config: RodfeedConfig, path: Path) -> AsyncIterator[None]:
    """The encoder nodes on the bus while inside."""
    if config.can.interface == "virtual":
        rig = SimulatedRig.from_config(config, Motion((150.0, 120.0, 25.0), [Hold(3600.0)]))
        async with PythonCanPort(config.can) as port:
            task = asyncio.create_task(run_live(rig, port))
            await asyncio.sleep(BOOT_WAIT_S)
            try:
                yield
            finally:
                task.cancel()
        return
    rodfeed = shutil.which("rodfeed", path=str(Path(sys.executable).parent)) or "rodfeed"
    environ = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    process = await asyncio.create_subprocess_exec(
        rodfeed, "sim-rig", "--config", str(path), stdout=subprocess.PIPE, env=environ
    )
    try:
        assert process.stdout is not None
        line = await asyncio.wait_for(process.stdout.readline(), 60.0)
        if not line:
            raise SystemExit(f"rodfeed sim-rig on {config.can.interface} did not start")
        assert json.loads(line).get("sim_rig") == "running", line
        await asyncio.sleep(BOOT_WAIT_S)
        yield
    finally:
        if process.returncode is None:
            process.terminate()
        await process.wait()


async def measure(config: RodfeedConfig, path: Path, startups: int) -> dict[str, list[float]]:
    """Start-up seconds per node, alone (`0x11`) and three at once (`0x11 with others`)."""
    times: dict[str, list[float]] = {}
    async with (
        _nodes(config, path),
        PythonCanPort(config.can) as port,
        CanopenMaster(port, config.can, config.sensors) as master,
    ):

        async def to_master() -> None:
            # What the gateway's CAN task does with an SDO response.
            async for frame in port.frames():
                if frame.arbitration_id in SDO_RESPONSE_IDS:
                    master.notify(frame)

        reader = asyncio.create_task(to_master())
        generation = 0
        for _ in range(startups):
            for node in master.plans:
                generation += 1
                report = await master.identify(Identify(node, generation, "bench"))
                if report.identity is None or report.unanswered:
                    raise SystemExit(f"node {node:#04x} did not answer: {report.unanswered}")
                times.setdefault(f"{node:#04x}", []).append(report.duration_s)
            generation += 1
            reports = await asyncio.gather(
                *(master.identify(Identify(n, generation, "bench")) for n in master.plans)
            )
            for report in reports:
                times.setdefault(f"{report.node_id:#04x} with others", []).append(report.duration_s)
        reader.cancel()
    return times


async def _can_open(interface: str, channel: str) -> bool:
    try:
        async with PythonCanPort(CanConfig(interface=interface, channel=channel)):
            return True
    except CanError:  # no msgpack, or no multicast route (inside user-mode Linux)
        return False


def _buses() -> list[str]:
    buses = ["virtual"]
    if asyncio.run(_can_open("udp_multicast", "bench-probe")):
        buses.append("udp_multicast")
    if vcan_available("vcan0"):
        buses.append("socketcan")
    return buses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bus", action="append", choices=["virtual", "udp_multicast", "socketcan"])
    parser.add_argument("--startups", type=int, default=30, help="per node (default 30)")
    args = parser.parse_args()
    channels = {"virtual": "bench", "udp_multicast": f"bench-{os.getpid()}", "socketcan": "vcan0"}
    with tempfile.TemporaryDirectory(prefix="rodfeed-bench-") as tmp:
        for bus in args.bus or _buses():
            config, path = _config(Path(tmp), bus, channels[bus])
            times = asyncio.run(measure(config, path, args.startups))
            print(f"{bus}: SDO start-up per node over {args.startups} start-ups, ms")
            for node, seconds in times.items():
                ms = [s * 1000.0 for s in seconds]
                print(f"  node {node:18s} median {statistics.median(ms):6.1f}  max {max(ms):6.1f}")


if __name__ == "__main__":
    main()
