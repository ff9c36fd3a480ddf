"""`rodfeed run` served by `rodfeed sim-rig` in another process (interfaces §9, §11).

Four real processes: Mosquitto (tests/support/broker.py), `rodfeed fake-robot`, `rodfeed
sim-rig` and `rodfeed run`, on one CAN bus that a tap in the test also reads (a candump
of its own, tests/support/canopen_tap.py). The bus is SocketCAN vcan0 inside user-mode Linux
(tests/uml/run-vcan-tests.sh), or, on the host, python-can's `udp_multicast` kept on
this machine (drivers/can/udp_multicast.py): the bus a machine without CAN has.

With serial numbers configured, one scenario shows: each node identified (the serial
read on the bus, `device-identified` with `startup_ms`), configured (the SDO writes on
the bus, read back) and started (NMT after the SDO); a feed the sim-rig's PLC asked for
at a stop served, its target where the rig truly stands; the node swapped by the
sim-rig (standard input) for one with another serial → 0x81 naming both serials; an
EMCY → 0x81 until the error reset.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import ipaddress
import itertools
import json
import os
import queue
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from compensation.evaluation import point_errors
from compensation.kinematics import POSE_KEYS
from compensation.teaching import format_teaching_csv
from config import RodfeedConfig
from config.links import CanConfig
from drivers.can import CanOpenError, udp_multicast
from drivers.can.bus import PythonCanPort
from drivers.can.events import classify
from drivers.can.frames import CanLayout, Frame
from drivers.can.plc_frames import PlcAnswer
from drivers.efort.fake_robot import FakeRobot
from gateway.commissioning import plan as commissioning
from gateway.demo.sim_rig import SimRigOptions, build_rig, plc_schedule
from gateway.shared import fitting
from tests.support.broker import Broker, Observer
from tests.support.can_buses import VCAN0
from tests.support.canopen_tap import (
    ANGLE,
    NODES,
    SERIAL_CONFIG,
    SERIALS,
    BusTap,
    assert_configured_then_started,
)
from tests.support.cli import RODFEED
from tests.support.deadline import eventually
from tests.support.gateway_harness import write_config

SEED = 4  # its first stop after the start is about 3 s in (gateway/demo/sim_rig.py)
PLACED = [0x00, 0x01, 0x02]
REFUSED = [0x81]
POSITION_TOLERANCE_MM = 2.0  # as `rodfeed demo` judges a placement
ANGLE_TOLERANCE_DEG = 1.0
# Python starts slowly inside user-mode Linux (its files come through hostfs): bounds
# on failure only.
STARTUP_TIMEOUT_S = 60.0
_channels = itertools.count()


def _multicast_ready() -> bool:
    if importlib.util.find_spec("msgpack") is not None:
        return True
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail("msgpack is missing (python-can's udp_multicast needs it); CI=true")
    return False


BUSES = [
    pytest.param(
        "udp_multicast",
        id="udp_multicast",
        marks=pytest.mark.skipif(not _multicast_ready(), reason="msgpack is not installed"),
    ),
    VCAN0,
]


@pytest.fixture(scope="module")
def rehearsal_model(tmp_path_factory: pytest.TempPathFactory, config: RodfeedConfig) -> Path:
    """The model an integrator fits before a rehearsal (`rodfeed plan --grid`, `simulate
    --seed`, `fit`): taught on the simulated rig the sim-rig of that seed is."""
    root = tmp_path_factory.mktemp("rehearsal")
    plan = root / "plan.csv"
    commissioning.write_plan(commissioning.plan(config, None, SEED, True, None), plan)
    teaching = commissioning.simulate(config, plan, seed=SEED, structure="geometric", exact=False)
    teach = root / "teach.csv"
    teach.write_text(format_teaching_csv(teaching))
    model = root / "model.json"
    fitting.fit(config, teach, model, "paper")
    return model


class Process:
    """A `rodfeed` subcommand: its standard output read line by line (JSON objects kept),
    its standard error in a file, its standard input a pipe."""

    def __init__(self, args: list[str], stderr: Path) -> None:
        environ = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
        self.stderr_path = stderr
        self._stderr = stderr.open("w")
        self.process = subprocess.Popen(
            [RODFEED, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            env=environ,
        )
        self.lines: queue.Queue[dict[str, Any]] = queue.Queue()
        self.seen: list[dict[str, Any]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            with contextlib.suppress(ValueError):
                self.lines.put(json.loads(line))

    def drain(self) -> None:
        """Every line so far into `seen`: `next_line` takes only later ones."""
        with contextlib.suppress(queue.Empty):
            while True:
                self.seen.append(self.lines.get_nowait())

    def tell(self, obj: dict[str, Any]) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps(obj) + "\n")
        self.process.stdin.flush()

    async def next_line(self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float) -> Any:
        """The next line (from here on) that `predicate` takes; every line is kept in `seen`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                if self.process.poll() is not None:
                    code = self.process.returncode
                    raise AssertionError(f"exited {code}: {self.errors()}") from None
                await asyncio.sleep(0.01)
                continue
            self.seen.append(line)
            if predicate(line):
                return line
        raise AssertionError(f"no such line within {timeout_s} s; seen {self.seen[-5:]}")

    def errors(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text()[-3000:]

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        self._stderr.close()
        return code


@contextlib.contextmanager
def started(args: list[str], stderr: Path) -> Iterator[Process]:
    process = Process(args, stderr)
    try:
        yield process
    finally:
        code = process.stop()
        errors = process.errors()
        assert "Traceback" not in errors, errors
        assert code == 0, f"{args[0]} exited {code}: {errors}"


class Scene:
    """What the test sees of the rehearsal: the gateway's MQTT events and state, the PLC
    answers on the bus, the sim-rig's lines."""

    def __init__(self, observer: Observer, tap: BusTap, sim: Process, layout: CanLayout) -> None:
        self.observer, self.tap, self.sim, self.layout = observer, tap, sim, layout

    def _payloads(self, suffix: str) -> list[bytes]:
        return [m.payload for m in list(self.observer.messages) if m.topic.endswith(suffix)]

    def events(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in map(json.loads, self._payloads("/events")) if e["event"] == kind]

    def state(self) -> dict[str, Any]:
        states = self._payloads("/state")
        return dict(json.loads(states[-1])) if states else {}

    def answers(self, sequence: int, since_s: float) -> list[int]:
        return [
            int(event.outcome)
            for at, frame in list(self.tap.frames)
            if at >= since_s
            and isinstance(event := classify(frame, self.layout), PlcAnswer)
            and event.sequence == sequence
        ]

    # What the processes do takes milliseconds; the deadline is for a user-mode Linux kernel
    # that shares its cores with another run (./dev test runs the vcan tests beside the
    # lowest versions' run), where they take seconds. Only a failure waits it out.
    async def until(
        self, predicate: Callable[[], bool], what: str, timeout_s: float = 15.0
    ) -> None:
        await eventually(predicate, timeout_s, what, poll_s=0.01)

    async def outcome(self, request: dict[str, Any], since_s: float) -> list[int]:
        """The PLC answers to one request the sim-rig printed, once final."""
        sequence = request["request"]["sequence"]

        def final() -> bool:
            got = self.answers(sequence, since_s)
            return bool(got) and (got[-1] >= 0x80 or got[-1] == PLACED[-1])

        await self.until(final, f"the answers to request {sequence}")
        return self.answers(sequence, since_s)

    async def feed_now(self) -> tuple[list[int], dict[str, Any]]:
        """The sim-rig's PLC asks now (standard input): its answers and the request."""
        self.sim.drain()  # a request printed before now is not this one
        since_s = time.monotonic()
        self.sim.tell({"command": "feed"})
        request = await self.sim.next_line(lambda line: "request" in line, 3.0)
        return await self.outcome(request, since_s), request

    async def event_for(self, kind: str, request: dict[str, Any]) -> dict[str, Any]:
        """The gateway's event of this kind for the request (MQTT may come after CAN)."""
        sequence = request["request"]["sequence"]

        def found() -> list[dict[str, Any]]:
            return [e for e in self.events(kind) if e.get("sequence") == sequence]

        await self.until(lambda: bool(found()), f"event {kind} of request {sequence}")
        (event,) = found()
        return event

    async def refusal(self, request: dict[str, Any]) -> str:
        return str((await self.event_for("refused", request))["message"])


@pytest.mark.timeout(120)
@pytest.mark.parametrize("interface", BUSES)
async def test_rodfeed_run_is_served_by_a_sim_rig_process(
    tmp_path: Path, broker: Broker, rehearsal_model: Path, config: RodfeedConfig, interface: str
) -> None:
    channel = "vcan0" if interface == "socketcan" else f"sim-rig-{uuid.uuid4().hex[:8]}"
    await _rehearse(tmp_path, broker, rehearsal_model, interface, channel, config)


async def _rehearse(
    tmp_path: Path,
    broker: Broker,
    model: Path,
    interface: str,
    channel: str,
    config: RodfeedConfig,
) -> None:
    # The fake robot in the test's own loop: one Python process fewer to start (slow
    # inside user-mode Linux), and `rodfeed fake-robot` has its own test.
    async with FakeRobot(speed_mm_s=20_000.0, speed_deg_s=3_000.0) as robot:
        config_path = write_config(
            tmp_path,
            robot,
            interface=interface,
            channel=channel,
            model=model,
            extra=SERIAL_CONFIG
            + "heartbeat_ms = 150\n"  # for the angle sensor
            + f'[mqtt]\nenabled = true\nhost = "{broker.host}"\nport = {broker.port}\n',
        )
        sim_args = ["sim-rig", "--config", str(config_path), "--seed", str(SEED)]
        sim_args += ["--plc-every", "1"]
        with Observer(broker).connect("rodfeed/#") as observer:
            async with BusTap(interface, channel) as tap:
                with (
                    started(sim_args, tmp_path / "sim-rig.err") as sim,
                    started(["run", "--config", str(config_path)], tmp_path / "run.err") as gateway,
                ):
                    layout = CanLayout.from_config(config.can, config.sensors)
                    scene = Scene(observer, tap, sim, layout)
                    started_s = time.monotonic()
                    hello = await sim.next_line(lambda line: "sim_rig" in line, STARTUP_TIMEOUT_S)
                    print(f"sim-rig running after {time.monotonic() - started_s:.1f} s")
                    assert {n: v["serial_number"] for n, v in hello["nodes"].items()} == SERIALS
                    await _identified_configured_started(scene, gateway)
                    await _a_feed_at_a_stop_is_served(scene)
                    await _a_swapped_node_is_refused(scene)
                    await _an_emergency_refuses_until_reset(scene)


async def _identified_configured_started(scene: Scene, gateway: Process) -> None:
    def ready() -> bool:
        return scene.state().get("state") == "ready" and len(scene.events("device-identified")) >= 3

    try:
        await scene.until(ready, "the gateway ready, every node identified", STARTUP_TIMEOUT_S)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; gateway: {gateway.errors()}") from None
    identified = {e["sensor"]: e for e in scene.events("device-identified")}
    for name, serial in SERIALS.items():
        assert identified[name]["identity"]["serial_number"] == serial
        assert identified[name]["startup_ms"] > 0
        assert scene.state()["sensors"][name]["identity"]["serial_number"] == serial
        print(f"SDO start-up {name}: {identified[name]['startup_ms']} ms")
    assert_configured_then_started(
        scene.tap, ANGLE, [(0x1017, 0, 150), (0x1800, 5, 20)], SERIALS["angle"]
    )
    for node in NODES:  # the others: their TPDO1 event timer only
        if node != ANGLE:
            serial = SERIALS[("lift", "translation")[NODES.index(node)]]
            assert_configured_then_started(scene.tap, node, [(0x1800, 5, 20)], serial)
    await scene.until(lambda: len(scene.tap.heartbeat_gaps_s(ANGLE)) >= 3, "heartbeats")
    gaps = scene.tap.heartbeat_gaps_s(ANGLE)
    assert 0.1 < sorted(gaps)[len(gaps) // 2] < 0.2, gaps  # at the 150 ms written


async def _a_feed_at_a_stop_is_served(scene: Scene) -> None:
    """The sim-rig's PLC asks at a stop: placed, at the pose where the rig truly is."""
    for _ in range(3):  # a request before the gateway was ready is refused; take the next
        request = await scene.sim.next_line(lambda line: "request" in line, 8.0)
        answers = await scene.outcome(request, 0.0)
        if answers == PLACED:
            break
    assert answers == PLACED, answers
    sent = await scene.event_for("sent", request)
    target = [sent["target"][k] for k in POSE_KEYS]
    true = [request["true"]["pose"][k] for k in POSE_KEYS]
    position_mm, angle_deg = point_errors(np.array([target]), np.array([true]))
    print(f"target vs true pose: {position_mm[0]:.3f} mm, {angle_deg[0]:.3f} deg")
    assert position_mm[0] < POSITION_TOLERANCE_MM
    assert angle_deg[0] < ANGLE_TOLERANCE_DEG


async def _a_swapped_node_is_refused(scene: Scene) -> None:
    scene.sim.tell({"command": "swap", "sensor": "lift", "serial_number": 4242})
    await scene.until(lambda: bool(scene.events("device-mismatch")), "device-mismatch")
    (mismatch,) = scene.events("device-mismatch")
    assert (mismatch["expected_serial"], mismatch["found_serial"]) == (1001, 4242)
    answers, request = await scene.feed_now()
    assert answers == REFUSED
    message = await scene.refusal(request)
    assert "expected serial 1001" in message
    assert "found serial 4242" in message
    await scene.until(
        lambda: scene.state()["sensors"]["lift"]["health"] == "wrong_device", "wrong_device"
    )
    # The right encoder back: identified again and used.
    scene.sim.tell({"command": "swap", "sensor": "lift", "serial_number": 1001})
    await scene.until(lambda: scene.state()["sensors"]["lift"]["health"] == "ok", "lift ok")


async def _an_emergency_refuses_until_reset(scene: Scene) -> None:
    scene.sim.tell(
        {"command": "emcy", "sensor": "translation", "error_code": 0x4210, "error_register": 9}
    )
    await scene.until(lambda: bool(scene.events("emergency")), "emergency")
    emcy = scene.events("emergency")[0]
    assert (emcy["error_code"], emcy["error_register"], emcy["active"]) == (0x4210, 9, True)
    for _ in range(2):  # refused, and again: until the reset, not once
        answers, request = await scene.feed_now()
        assert answers == REFUSED
        assert "0x4210" in await scene.refusal(request)
    scene.sim.tell({"command": "clear-emcy", "sensor": "translation"})
    await scene.until(lambda: scene.events("emergency")[-1]["active"] is False, "error reset")
    await scene.until(
        lambda: scene.state()["sensors"]["translation"]["health"] == "ok", "translation ok"
    )
    answers, _ = await scene.feed_now()
    assert answers == PLACED


# ------------------------------------------------ the cross-process bus, and the PLC


@pytest.mark.timeout(10)
@pytest.mark.skipif(not _multicast_ready(), reason="msgpack is not installed")
async def test_udp_multicast_channels_stay_on_this_machine_apart_and_deaf_to_their_echo() -> None:
    name = f"apart-{uuid.uuid4().hex[:8]}"
    group = ipaddress.IPv6Address(udp_multicast.group_for(name))
    # Interface-local scope (RFC 4291: ffX1): the kernel never transmits it.
    assert group.packed[:2] == b"\xff\x11"
    assert udp_multicast.group_for(name) == str(group)  # the same in every process
    assert udp_multicast.group_for("239.74.163.2") == "239.74.163.2"  # an address as given
    with pytest.raises(CanOpenError, match="not a multicast"):
        udp_multicast.group_for("127.0.0.1")

    def port(channel: str, **options: Any) -> PythonCanPort:
        return PythonCanPort(CanConfig(interface="udp_multicast", channel=channel), **options)

    sender, peer, other = port(name), port(name), port(f"{name}-other")
    loud = port(name, receive_own_messages=True)
    async with sender, peer, other, loud:
        await sender.send(Frame(0x123, b"\x01"))
        await loud.send(Frame(0x124, b"\x02"))
        await eventually(lambda: peer.health.rx_frames == 2, 2.0, "both frames at the peer")
        await asyncio.sleep(0.1)  # for anything that should not come
        assert [(await peer.recv()).arbitration_id for _ in range(2)] == [0x123, 0x124]
        assert sender.health.rx_frames == 1  # the other's, not its own
        assert loud.health.rx_frames == 2  # its own too, as asked
        assert other.health.rx_frames == 0  # another channel is another bus


def test_the_plc_asks_at_stops_and_not_before_a_master_could_be_ready(
    config: RodfeedConfig,
) -> None:
    rig = build_rig(config, SimRigOptions(seed=SEED, duration_s=60.0))
    times_s = plc_schedule(rig.motion, 1.0)
    assert times_s
    assert times_s[0] >= 1.0  # the first stop, at power-up, is not asked at
    for at_s, after_s in itertools.pairwise(times_s):
        assert after_s - at_s >= 1.0
    for at_s in times_s:
        (hold,) = [h for h in rig.motion.holds if h.start_s <= at_s <= h.end_s]
        assert hold.end_s - at_s >= 0.5  # still standing when the gateway reads it
