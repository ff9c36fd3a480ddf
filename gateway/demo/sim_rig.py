"""`rodfeed sim-rig` (interfaces §11): the simulated rig as a process of its own, on any
python-can bus, for a `rodfeed run` on the same bus to serve.

Its encoder nodes boot, answer SDO from the EDS, send heartbeats and TPDO1s at their
configured timing while the rig moves at random and stops (`drivers.sim`); with
`plc_every_s` its PLC asks for a feed at a stop every so many seconds. It answers
nothing else. Standard output is JSON, one object a line:

    {"sim_rig": "running", ...}          once, when the bus is open and the nodes boot
    {"request": {...}, "true": {...}}    each PLC request it sent, with the rig's true
                                         sensor values and true feed pose at that time
    {"told": {...}} / {"error": "..."}   for each command read from standard input

Standard input takes, one JSON object a line, device faults while it runs
(`drivers.sim.faults.rig_command_from_json`: swap, emcy, clear-emcy, abort-writes,
delay-sdo) and `{"command": "feed"}` (the PLC asks for a feed now), so a test or an
integrator can swap a node or raise an EMCY and see what a feed gets.

Which bus (both processes must name the same one; `--interface`/`--channel` here, `[can]`
or RODFEED_CAN__INTERFACE / RODFEED_CAN__CHANNEL for both):

* **`udp_multicast`** — a machine without CAN (python-can's interface, with `msgpack`).
  A channel that is a name (the default `rodfeed`) is a bus on this machine only: an
  interface-local IPv6 multicast group derived from the name, which the kernel never
  puts on a wire; every port ignores its own echo and other channels' traffic
  (`drivers.can.udp_multicast`). Tried and verified here, between processes::

      RODFEED_CAN__INTERFACE=udp_multicast rodfeed run --config rig.toml
      rodfeed sim-rig --config rig.toml --interface udp_multicast --plc-every 5

  (`virtual` is one process only; `socketcand` and python-can-remote each need a
  server, and socketcand itself needs SocketCAN.)
* **`socketcan`** on `vcan0` — the rig PC's kind of bus (`modprobe vcan; ip link add
  dev vcan0 type vcan; ip link set up vcan0`). Where the kernel has no CAN (these
  development machines), inside user-mode Linux: tests/uml/run-vcan-tests.sh.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from config import RodfeedConfig
from config.base import SENSOR_NAMES
from config.links import CanConfig
from drivers.can import CanError
from drivers.can.bus import CanPort, PythonCanPort
from drivers.can.frames import CanLayout
from drivers.can.plc_frames import PlcCommand, PlcRequest, encode_plc_request
from drivers.sim.faults import RigCommand, rig_command_from_json
from drivers.sim.live import run_live
from drivers.sim.motion import Motion, random_motion
from drivers.sim.traffic import SimulatedRig
from drivers.sim.truth import GroundTruth

# Without --duration the rig runs until stopped; its random motion is drawn for this
# long, and after it the rig stands still (a rehearsal does not last a day).
UNBOUNDED_MOTION_S = 6 * 3600.0
# A request goes this far into a stop, and only into a stop this long: the rig is still
# there when the gateway reads the sensors and the robot moves.
REQUEST_INTO_HOLD_S = 0.4
MIN_HOLD_S = 1.0
REHEARSAL_SPEED_MM_S = 200.0
REHEARSAL_SPEED_DEG_S = 40.0
REHEARSAL_HOLD_S = (1.2, 2.5)


@dataclass(frozen=True)
class SimRigOptions:
    seed: int = 1
    duration_s: float | None = None
    plc_every_s: float | None = None
    interface: str | None = None
    channel: str | None = None


def plc_schedule(motion: Motion, every_s: float) -> list[float]:
    """When the PLC asks for a feed: at the first stop at least `every_s` after the
    previous request, a little into the stop (seconds of the rig's time). The start counts
    as a request: the rig stands at its first stop from power-up, before any master could
    have started its nodes."""
    times: list[float] = []
    last_s = 0.0
    for hold in motion.holds:
        at_s = hold.start_s + REQUEST_INTO_HOLD_S
        if hold.end_s - hold.start_s >= MIN_HOLD_S and at_s - last_s >= every_s:
            times.append(at_s)
            last_s = at_s
    return times


def build_rig(config: RodfeedConfig, options: SimRigOptions) -> SimulatedRig:
    motion = random_motion(
        config.working_range,
        options.duration_s or UNBOUNDED_MOTION_S,
        options.seed,
        # A rehearsal's pace (as `rodfeed demo`): a stop every few seconds, not every
        # half minute as at random_motion's default speeds.
        max_speed_mm_s=REHEARSAL_SPEED_MM_S,
        max_speed_deg_s=REHEARSAL_SPEED_DEG_S,
        hold_range_s=REHEARSAL_HOLD_S,
        margin_mm=10.0,
        margin_deg=2.0,
    )
    return SimulatedRig.from_config(config, motion, seed=options.seed)


def request_line(
    rig: SimulatedRig, truth: GroundTruth, request: PlcRequest, t_s: float
) -> dict[str, Any]:
    """What is printed for a request sent: it, and where the rig truly stands."""
    values = rig.motion.true_values_at(t_s)
    pose = truth.pose(np.array([values], dtype=float))[0]
    return {
        "request": {
            "command": request.command.name.lower(),
            "sequence": request.sequence,
            "rod": request.rod_index,
            "t_s": round(t_s, 6),
        },
        "true": {
            "height_mm": values.height_mm,
            "translation_mm": values.translation_mm,
            "angle_deg": values.angle_deg,
            "pose": dict(zip("xyzabc", (float(v) for v in pose), strict=True)),
        },
    }


# Standard input's own command besides the rig's device faults: the PLC asks now.
FEED_NOW = {"command": "feed"}


def _read_stdin(
    loop: asyncio.AbstractEventLoop,
    faults: asyncio.Queue[RigCommand],
    feeds: asyncio.Queue[None],
    emit: Callable[[dict[str, Any]], None],
) -> None:
    """A thread: standard input may be a pipe, a terminal or /dev/null, and the event
    loop's pipe readers refuse some of those."""
    for raw in sys.stdin:
        line = raw.strip()
        if not line:
            continue
        try:
            obj = json.loads(line)
            if obj == FEED_NOW:
                loop.call_soon_threadsafe(feeds.put_nowait, None)
                continue
            command = rig_command_from_json(obj)
        except ValueError as exc:  # json.JSONDecodeError is a ValueError
            loop.call_soon_threadsafe(emit, {"error": f"not a rig command: {exc}"})
            continue
        told = {"command": type(command).__name__, **dataclasses.asdict(command)}
        loop.call_soon_threadsafe(faults.put_nowait, command)
        loop.call_soon_threadsafe(emit, {"told": told})


async def _plc(
    port: CanPort,
    layout: CanLayout,
    *,
    times_s: list[float],
    feeds: asyncio.Queue[None],
    rig_time: Callable[[], float],
    sent: Callable[[PlcRequest, float], None],
) -> None:
    """The rig's PLC: a feed request at each of `times_s`, and one for each `feeds`;
    sequence 1, 2, … wrapping at 256, a new rod each time."""
    pending = iter(times_s)
    next_s = next(pending, None)
    sequence = 0
    while True:
        wait_s = None if next_s is None else max(0.0, next_s - rig_time())
        try:
            async with asyncio.timeout(wait_s):
                await feeds.get()
        except TimeoutError:
            next_s = next(pending, None)
        sequence += 1
        request = PlcRequest(PlcCommand.FEED, sequence % 256, sequence)
        await port.send(encode_plc_request(request.command, request.sequence, sequence, layout))
        sent(request, rig_time())


def _bus_config(config: RodfeedConfig, options: SimRigOptions) -> CanConfig:
    """The configured bus, with the interface and channel the options name instead."""
    return config.can.model_copy(
        update={
            k: v
            for k, v in (("interface", options.interface), ("channel", options.channel))
            if v is not None
        }
    )


def _running_line(
    config: RodfeedConfig, can: CanConfig, options: SimRigOptions, rig: SimulatedRig
) -> dict[str, Any]:
    """The first line: which bus, which seed, the nodes and their serials."""
    return {
        "sim_rig": "running",
        "interface": can.interface,
        "channel": can.channel,
        "seed": options.seed,
        "nodes": {
            name: {
                "node": getattr(config.sensors, name).node_id,
                "serial_number": rig.serial_number(name),
            }
            for name in SENSOR_NAMES
        },
        "plc_every_s": options.plc_every_s,
    }


async def serve_sim_rig(
    config: RodfeedConfig,
    options: SimRigOptions,
    emit: Callable[[dict[str, Any]], None],
    stop: asyncio.Event,
    *,
    faults: asyncio.Queue[RigCommand] | None = None,
    feeds: asyncio.Queue[None] | None = None,
    read_stdin: bool = True,
) -> None:
    """Run the rig until `stop` or its duration; raises CanError if the bus fails.
    `faults` and `feeds` are what standard input tells (given: also, for a caller in
    the same process)."""
    can = _bus_config(config, options)
    rig = build_rig(config, options)
    truth = GroundTruth.from_seed(config.rig, options.seed)
    layout = CanLayout.from_config(can, config.sensors)
    faults = faults if faults is not None else asyncio.Queue()
    feeds = feeds if feeds is not None else asyncio.Queue()
    times_s = [] if options.plc_every_s is None else plc_schedule(rig.motion, options.plc_every_s)
    loop = asyncio.get_running_loop()

    async with PythonCanPort(can) as port:
        emit(_running_line(config, can, options, rig))
        if read_stdin:
            threading.Thread(
                target=_read_stdin,
                args=(loop, faults, feeds, emit),
                name="sim-rig-stdin",
                daemon=True,
            ).start()
        zero_s = loop.time()

        def rig_time() -> float:
            return loop.time() - zero_s

        def sent(request: PlcRequest, t_s: float) -> None:
            emit(request_line(rig, truth, request, t_s))

        try:
            async with asyncio.TaskGroup() as group:
                rig_task = group.create_task(
                    run_live(
                        rig,
                        port,
                        loop.time,
                        duration_s=options.duration_s,
                        commands=faults,
                        start_s=zero_s,
                    )
                )
                plc_task = group.create_task(
                    _plc(port, layout, times_s=times_s, feeds=feeds, rig_time=rig_time, sent=sent)
                )
                stopper = group.create_task(stop.wait())
                await asyncio.wait({rig_task, stopper}, return_when=asyncio.FIRST_COMPLETED)
                for task in (rig_task, plc_task, stopper):
                    task.cancel()
        except* CanError as group_error:  # the bus failed under the rig or its PLC
            raise group_error.exceptions[0] from None
