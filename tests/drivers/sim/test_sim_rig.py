"""The simulated rig's CAN side: traffic, sensor truth, faults, logs, live mode, fixtures."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import sys
import time
import uuid
from pathlib import Path
from types import ModuleType
from typing import Any

import can
import numpy as np
import pytest

from config import RodfeedConfig
from config.links import CanConfig
from drivers.can.bus import PythonCanPort
from drivers.can.canopen_frames import (
    Heartbeat,
    NmtCommand,
    NmtState,
    TpdoPosition,
    encode_nmt_start,
)
from drivers.can.encoders import EncoderTracker
from drivers.can.events import classify
from drivers.can.frames import CanLayout, Frame, Malformed
from drivers.can.plc_frames import Outcome, PlcCommand, PlcRequest
from drivers.sim.candump import frames_to_messages, read_candump_log, write_candump_log
from drivers.sim.faults import (
    ImplausibleValue,
    MalformedFrame,
    NmtStartScript,
    PlcRequestScript,
    PreOperationalDrop,
    StalePdo,
    WaterDrift,
)
from drivers.sim.live import run_live
from drivers.sim.motion import Hold, Motion, MoveTo, random_motion
from drivers.sim.sensors import SensorTruth
from drivers.sim.traffic import DEFAULT_EPOCH_S, SimulatedRig
from drivers.sim.truth import GroundTruth, judge_placement
from tests.support.paths import CAN_LOGS

FIXTURES = CAN_LOGS
LIFT, TRANSLATION, ANGLE = 0x11, 0x12, 0x13
NODES = (LIFT, TRANSLATION, ANGLE)


def _load_make_fixtures() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_fixtures", FIXTURES / "make_fixtures.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    # Its dataclasses look their module up in sys.modules while they are built.
    sys.modules.setdefault("make_fixtures", module)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def layout(config: RodfeedConfig) -> CanLayout:
    return CanLayout.from_config(config.can, config.sensors)


def _rig(config: RodfeedConfig, motion: Motion | None = None, **options: Any) -> SimulatedRig:
    motion = motion or Motion((150.0, 120.0, 25.0), [Hold(3.0)])
    return SimulatedRig.from_config(config, motion, seed=11, **options)


def _rel_s(frame: Frame) -> float:
    return frame.timestamp_s - DEFAULT_EPOCH_S


def _events(frames: list[Frame], layout: CanLayout) -> list[object]:
    return [classify(f, layout) for f in frames]


def _pdo_times(frames: list[Frame], layout: CanLayout, node_id: int) -> list[float]:
    return [
        _rel_s(f)
        for f in frames
        if isinstance(classify(f, layout), TpdoPosition)
        if f.arbitration_id == layout.tpdo1_id(node_id)
    ]


async def _receive_until(
    port: PythonCanPort,
    layout: CanLayout,
    started_s: float,
    until_s: float,
    received: list[tuple[float, object]],
) -> None:
    """Take frames from `port` until `until_s` after `started_s` (monotonic) into
    `received`, classified, with their arrival time since `started_s`."""
    while (left_s := until_s - (time.monotonic() - started_s)) > 0:
        try:
            async with asyncio.timeout(left_s):
                frame = await port.recv()
        except TimeoutError:
            return
        received.append((time.monotonic() - started_s, classify(frame, layout)))


def test_traffic_decodes_into_the_expected_events(config: RodfeedConfig, layout: CanLayout) -> None:
    script = [
        PlcRequestScript(0.5, PlcCommand.FEED, 1, 12),
        PlcRequestScript(1.0, PlcCommand.FEED, 1, 12),
        PlcRequestScript(1.5, PlcCommand.UNLOAD, 2, 12),
        PlcRequestScript(2.0, PlcCommand.ABORT, 3, 0),
    ]
    frames = _rig(config, plc_requests=script, heartbeat_period_s=0.05).generate(2.5)
    events = _events(frames, layout)

    assert not [
        e for e in events if not isinstance(e, TpdoPosition | Heartbeat | NmtCommand | PlcRequest)
    ]
    assert [e.node_id for e in events[:3]] == list(NODES)  # type: ignore[attr-defined]
    assert all(isinstance(e, Heartbeat) and e.state is NmtState.BOOT_UP for e in events[:3])
    nmt = [e for e in events if isinstance(e, NmtCommand)]
    assert [(e.command, e.node_id) for e in nmt] == [(0x01, 0)]
    assert 0.1 <= nmt[0].timestamp_s - DEFAULT_EPOCH_S < 0.102
    requests = [e for e in events if isinstance(e, PlcRequest)]
    assert [(r.command, r.sequence, r.rod_index) for r in requests] == [
        (s.command, s.sequence, s.rod_index) for s in script
    ]
    for request, scripted in zip(requests, script, strict=True):
        assert 0 <= request.timestamp_s - DEFAULT_EPOCH_S - scripted.t_s < 0.002
    # ~50 PDOs per second per node once started, with only a little jitter.
    for node in NODES:
        times = np.array(_pdo_times(frames, layout, node))
        assert 115 <= len(times) <= 121
        gaps_ms = np.diff(times) * 1000.0
        assert gaps_ms.min() > 18.5
        assert gaps_ms.max() < 21.5
    stamps = [f.timestamp_s for f in frames]
    assert stamps == sorted(stamps)
    assert len(set(stamps)) == len(stamps)  # one frame at a time on the wire


def test_pdo_length_8_pads_and_still_decodes(config: RodfeedConfig, layout: CanLayout) -> None:
    frames = _rig(config, pdo_length_bytes=8).generate(0.5)
    pdos = [f for f in frames if isinstance(classify(f, layout), TpdoPosition)]
    assert pdos
    assert all(len(f.data) == 8 and f.data[4:] == bytes(4) for f in pdos)


def test_counts_map_back_to_the_truth_within_one_count(
    config: RodfeedConfig, layout: CanLayout
) -> None:
    motion = random_motion(config.working_range, 8.0, seed=5)
    rig = _rig(config, motion)
    frames = rig.generate(8.0)
    by_node = {e.node_id: (i, e) for i, e in enumerate(rig.sensors.encoders)}
    checked = 0
    for frame in frames:
        event = classify(frame, layout)
        if not isinstance(event, TpdoPosition):
            continue
        index, encoder = by_node[event.node_id]
        truth = motion.true_values_at(_rel_s(frame))[index]
        assert abs(encoder.value_for(event.count) - truth) <= abs(encoder.coefficient)
        checked += 1
    assert checked > 1000
    # The configured (corrected) coefficients are not quite the true ones.
    for encoder in rig.sensors.encoders:
        configured = getattr(config.sensors, encoder.name)
        assert encoder.coefficient != configured.coefficient
        assert abs(encoder.coefficient / configured.coefficient - 1.0) < 5e-4


def test_random_motion_stays_in_range_at_realistic_speeds(config: RodfeedConfig) -> None:
    wr = config.working_range
    motion = random_motion(wr, 300.0, seed=9)
    assert motion.duration_s >= 300.0
    # A full-range move takes tens of seconds at these speeds.
    assert len(motion.holds) >= 8
    for t_s in np.linspace(0.0, motion.duration_s, 2000):
        h, tr, a = motion.true_values_at(float(t_s))
        assert wr.height_mm.contains(h)
        assert wr.translation_mm.contains(tr)
        assert wr.angle_deg.contains(a)
    speed_h, speed_l, speed_t = motion.max_speeds()
    assert max(speed_h, speed_l) <= 50.0 + 1e-9
    assert speed_t <= 10.0 + 1e-9
    assert random_motion(wr, 300.0, seed=9).segments == motion.segments
    assert random_motion(wr, 300.0, seed=10).segments != motion.segments


def test_motion_script_interpolates_and_holds() -> None:
    motion = Motion((0.0, 0.0, 0.0), [Hold(1.0), MoveTo(2.0, 100.0, -40.0, 20.0), Hold(1.0)])
    assert motion.true_values_at(0.5) == (0.0, 0.0, 0.0)
    assert motion.true_values_at(2.0) == pytest.approx((50.0, -20.0, 10.0))
    assert motion.true_values_at(3.5) == (100.0, -40.0, 20.0)
    assert motion.true_values_at(99.0) == (100.0, -40.0, 20.0)
    assert [(w.start_s, w.end_s) for w in motion.holds] == [(0.0, 1.0), (3.0, 4.0)]


def test_nodes_send_no_pdo_before_the_nmt_start(config: RodfeedConfig, layout: CanLayout) -> None:
    frames = _rig(config, heartbeat_period_s=0.1).generate(
        1.5, nmt_starts=(NmtStartScript(0.35, LIFT), NmtStartScript(0.7))
    )
    events = _events(frames, layout)
    first_pdo = {n: min(_pdo_times(frames, layout, n)) for n in NODES}
    assert 0.35 < first_pdo[LIFT] < 0.35 + 0.021
    assert 0.7 < first_pdo[TRANSLATION] < 0.7 + 0.021
    assert 0.7 < first_pdo[ANGLE] < 0.7 + 0.021
    for event in events:
        if isinstance(event, Heartbeat) and event.node_id == ANGLE:
            t_s = event.timestamp_s - DEFAULT_EPOCH_S
            if 0.01 < t_s < 0.7:
                assert event.state is NmtState.PRE_OPERATIONAL
            elif t_s > 0.7:
                assert event.state is NmtState.OPERATIONAL
    # Without any start the nodes stay silent but for their heartbeats.
    silent = _rig(config).generate(1.0, nmt_starts=())
    assert not [f for f in silent if isinstance(classify(f, layout), TpdoPosition)]


def test_stale_window_silences_one_node_only(config: RodfeedConfig, layout: CanLayout) -> None:
    frames = _rig(config, faults=[StalePdo("translation", 1.0, 2.0)]).generate(3.0)
    stale = _pdo_times(frames, layout, TRANSLATION)
    assert not [t for t in stale if 1.0 + 0.002 < t < 2.0]
    assert [t for t in stale if 0.9 < t < 1.0]
    assert [t for t in stale if 2.0 <= t < 2.1]
    lift = _pdo_times(frames, layout, LIFT)
    assert len([t for t in lift if 1.0 < t < 2.0]) >= 49


def test_preoperational_drop_and_restart(config: RodfeedConfig, layout: CanLayout) -> None:
    fault = PreOperationalDrop("angle", 1.0, restart_s=2.0)
    frames = _rig(config, faults=[fault], heartbeat_period_s=0.25).generate(3.0)
    events = _events(frames, layout)
    drop = [
        e
        for e in events
        if isinstance(e, Heartbeat)
        and e.node_id == ANGLE
        and e.state is NmtState.PRE_OPERATIONAL
        and e.timestamp_s - DEFAULT_EPOCH_S > 0.5
    ]
    assert drop
    assert abs(drop[0].timestamp_s - DEFAULT_EPOCH_S - 1.0) < 0.002
    restart = [e for e in events if isinstance(e, NmtCommand) and e.node_id == ANGLE]
    assert len(restart) == 1
    assert abs(restart[0].timestamp_s - DEFAULT_EPOCH_S - 2.0) < 0.002
    angle_pdos = _pdo_times(frames, layout, ANGLE)
    assert not [t for t in angle_pdos if 1.001 < t < 2.0]
    assert [t for t in angle_pdos if 2.0 < t < 2.03]


def test_implausible_value_and_water_drift(config: RodfeedConfig, layout: CanLayout) -> None:
    faults = [
        ImplausibleValue("lift", 0.5, 1.0, reads=900.0),
        WaterDrift("translation", 1.0, rate_counts_per_s=200.0, end_s=2.0),
    ]
    rig = _rig(config, faults=faults)
    cfg = config.sensors
    assert rig.sample_at(0.7).counts[0] == rig.sensors.lift.count_for(900.0)
    assert cfg.lift.coefficient * rig.sample_at(0.7).counts[0] > cfg.lift.max_value
    assert rig.sample_at(1.1).counts[0] == rig.sample_at(1.1).true_counts[0]
    drift = [rig.sample_at(t).counts[1] - rig.sample_at(t).true_counts[1] for t in (0.9, 1.5, 2.5)]
    assert drift == [0, 100, 200]
    frames = rig.generate(1.2)
    lift_counts = {
        round(_rel_s(f), 2): e.count
        for f in frames
        if isinstance(e := classify(f, layout), TpdoPosition) and e.node_id == LIFT
    }
    inside = [c for t, c in lift_counts.items() if 0.5 < t < 1.0]
    assert inside
    assert set(inside) == {rig.sensors.lift.count_for(900.0)}


def test_malformed_frames_appear_as_malformed(config: RodfeedConfig, layout: CanLayout) -> None:
    faults = [
        MalformedFrame(0.5, "short_tpdo", "lift"),
        MalformedFrame(0.6, "unknown_heartbeat_state", "angle"),
        MalformedFrame(0.7, "short_plc_request", sequence=9),
        MalformedFrame(0.8, "remote_tpdo", "lift"),
    ]
    frames = _rig(config, faults=faults).generate(1.0)
    malformed = [(f, e) for f in frames if isinstance(e := classify(f, layout), Malformed)]
    assert [(f.arbitration_id, round(_rel_s(f), 2)) for f, _ in malformed] == [
        (0x191, 0.5),
        (0x713, 0.6),
        (0x210, 0.7),
        (0x191, 0.8),
    ]
    assert len(malformed[0][0].data) == 2
    assert malformed[1][0].data == b"\x42"
    assert malformed[2][0].data == bytes((0x01, 9))
    assert malformed[3][0].is_remote
    assert not [f for f in frames if isinstance(classify(f, layout), PlcRequest)]


def test_candump_log_round_trips_through_python_can(
    config: RodfeedConfig, layout: CanLayout, tmp_path: Path
) -> None:
    faults = [MalformedFrame(0.3, "remote_tpdo", "lift"), MalformedFrame(0.4, "short_tpdo")]
    script = [PlcRequestScript(0.45, PlcCommand.FEED, 200, 65535)]
    frames = _rig(config, faults=faults, plc_requests=script).generate(0.6)
    path = tmp_path / "traffic.log"
    write_candump_log(frames, path, channel="vcan0")
    first = path.read_text().splitlines()[0]
    assert first == f"({frames[0].timestamp_s:.6f}) vcan0 711#00 R"

    with can.LogReader(str(path)) as reader:
        messages = list(reader)
    assert len(messages) == len(frames)
    for frame, message in zip(frames, messages, strict=True):
        assert message.arbitration_id == frame.arbitration_id
        assert bytes(message.data) == frame.data
        assert message.is_remote_frame == frame.is_remote
        assert not message.is_extended_id
        assert round(message.timestamp * 1e6) == round(frame.timestamp_s * 1e6)
        assert message.timestamp == frame.timestamp_s
    assert read_candump_log(path) == frames
    assert [m.channel for m in frames_to_messages(frames[:2], "can1")] == ["can1", "can1"]


def test_judge_placement(config: RodfeedConfig) -> None:
    truth = GroundTruth.from_seed(config.rig, seed=3)
    values = (150.0, 120.0, 25.0)
    pose = truth.pose(np.array([values]))[0]
    exact = judge_placement(pose, values, truth)
    assert exact.success
    assert exact.position_error_mm < 1e-9
    assert exact.angle_error_deg < 1e-6

    near = pose.copy()
    near[:3] += np.array([1.0, 1.0, 1.0])  # 1.73 mm
    assert judge_placement(near, values, truth).success
    far = pose.copy()
    far[0] += 2.1
    verdict = judge_placement(far, values, truth)
    assert not verdict.success
    assert verdict.position_error_mm == pytest.approx(2.1)
    twisted = pose.copy()
    twisted[5] += 1.2  # about the tool axis
    verdict = judge_placement(twisted, values, truth)
    assert not verdict.success
    assert verdict.angle_error_deg == pytest.approx(1.2, abs=1e-6)
    # The rig truly stands elsewhere than the target was computed for.
    assert not judge_placement(pose, (150.0, 124.0, 25.0), truth).success


async def test_live_rig_answers_an_nmt_start(config: RodfeedConfig, layout: CanLayout) -> None:
    can_config = CanConfig(interface="virtual", channel=f"rig-{uuid.uuid4().hex}")
    script = [PlcRequestScript(0.5, PlcCommand.FEED, 5, 2)]
    rig = _rig(config, plc_requests=script, heartbeat_period_s=0.1)
    answers: list[object] = []

    received: list[tuple[float, object]] = []
    async with PythonCanPort(can_config) as rig_port, PythonCanPort(can_config) as gateway:
        started = time.monotonic()
        task = asyncio.create_task(run_live(rig, rig_port, duration_s=1.2, on_event=answers.append))
        await _receive_until(gateway, layout, started, 0.3, received)
        start_sent_s = time.monotonic() - started
        await gateway.send(encode_nmt_start(0, layout))
        await _receive_until(gateway, layout, started, 1.0, received)
        await asyncio.wait_for(task, timeout=3.0)
    before = [e for t, e in received if t < start_sent_s]
    after = [e for t, e in received if t >= start_sent_s]
    assert not [e for e in before if isinstance(e, TpdoPosition)]
    assert [e.state for e in before if isinstance(e, Heartbeat)][:3] == [NmtState.BOOT_UP] * 3
    pdo_nodes = {e.node_id for e in after if isinstance(e, TpdoPosition)}
    assert pdo_nodes == set(NODES)
    assert len([e for e in after if isinstance(e, TpdoPosition)]) > 60
    requests = [e for e in after if isinstance(e, PlcRequest)]
    assert [(r.sequence, r.rod_index) for r in requests] == [(5, 2)]
    assert any(isinstance(e, NmtCommand) for e in answers)


async def test_live_rig_stops_on_cancel(config: RodfeedConfig) -> None:
    can_config = CanConfig(interface="virtual", channel=f"rig-{uuid.uuid4().hex}")

    async def scenario() -> bool:
        async with PythonCanPort(can_config) as port:
            task = asyncio.create_task(run_live(_rig(config), port))
            await asyncio.sleep(0.1)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await asyncio.wait_for(task, timeout=1.0)
            return task.cancelled()

    assert await scenario()


def test_fixtures_on_disk_equal_the_generator(tmp_path: Path) -> None:
    make_fixtures = _load_make_fixtures()
    written = make_fixtures.write_fixtures(tmp_path)
    names = sorted(p.name for p in written)
    on_disk = sorted(p.name for p in FIXTURES.iterdir() if p.suffix in {".log", ".json", ".md"})
    assert names == on_disk
    for path in written:
        assert path.read_bytes() == (FIXTURES / path.name).read_bytes(), path.name


def _fixture_names() -> list[str]:
    return sorted(p.name.removesuffix(".truth.json") for p in FIXTURES.glob("*.truth.json"))


@pytest.mark.parametrize("name", _fixture_names())
def test_fixture_expectations_hold_for_the_encoder_tracker(
    name: str, config: RodfeedConfig, layout: CanLayout
) -> None:
    """Replay the committed log through the gateway's own sensor tracking: the sensor
    side of each expected outcome must already hold there."""
    truth = json.loads((FIXTURES / f"{name}.truth.json").read_text())
    frames = read_candump_log(FIXTURES / f"{name}.log")
    assert 300 <= len(frames) <= 2000
    tracker = EncoderTracker(config.can, config.sensors)
    expectations = iter(truth["requests"])
    wr = config.working_range
    served = 0
    for frame in frames:
        event = classify(frame, layout)
        tracker.observe(event, frame.timestamp_s)
        if not isinstance(event, PlcRequest):
            continue
        expected = next(expectations)
        assert (event.sequence, event.command.name.lower()) == (
            expected["sequence"],
            expected["command"],
        )
        snapshot = tracker.snapshot(frame.timestamp_s)
        refusal = snapshot.refusal()
        outcome = Outcome[expected["expected"]]
        if outcome in (Outcome.SENSOR_STALE, Outcome.IMPLAUSIBLE):
            assert refusal is not None
            assert refusal.outcome is outcome
            continue
        assert refusal is None, refusal
        h, tr, a = (r.value for r in snapshot.readings)
        assert h is not None
        assert tr is not None
        assert a is not None
        inside = (
            wr.height_mm.contains(h) and wr.translation_mm.contains(tr) and wr.angle_deg.contains(a)
        )
        assert inside == (outcome is Outcome.TARGET_SENT)
        true = expected["true_values"]
        assert abs(h - true["height_mm"]) < 0.5
        assert abs(tr - true["translation_mm"]) < 0.5
        assert abs(a - true["angle_deg"]) < 0.2
        served += 1
    assert next(expectations, None) is None
    assert served >= 1


def test_sensor_truth_is_seeded(config: RodfeedConfig) -> None:
    a = SensorTruth.from_config(config.sensors, 1)
    assert SensorTruth.from_config(config.sensors, 1) == a
    assert SensorTruth.from_config(config.sensors, 2) != a
    for encoder in a.encoders:
        assert abs(encoder.zero_count) <= 3
        assert encoder.value_for(encoder.count_for(123.4)) == pytest.approx(
            123.4, abs=encoder.coefficient
        )
    exact = SensorTruth.exact(config.sensors)
    assert exact.lift.coefficient == config.sensors.lift.coefficient


async def test_live_preop_drop_ignores_starts_until_restart_time(
    config: RodfeedConfig, layout: CanLayout
) -> None:
    """Live, the gateway restarts the node at once; the device only comes back once its
    fault is over (`restart_s`), so the drop stays visible on a live bus too."""
    can_config = CanConfig(interface="virtual", channel=f"rig-{uuid.uuid4().hex}")
    rig = _rig(config, faults=[PreOperationalDrop("angle", 0.3, restart_s=0.6)])

    received: list[tuple[float, object]] = []
    async with PythonCanPort(can_config) as rig_port, PythonCanPort(can_config) as gateway:
        started = time.monotonic()
        task = asyncio.create_task(run_live(rig, rig_port, duration_s=1.0))
        for at_s, node in ((0.1, 0), (0.45, ANGLE), (0.7, ANGLE), (1.05, -1)):
            await _receive_until(gateway, layout, started, at_s, received)
            if node >= 0:
                await gateway.send(encode_nmt_start(node, layout))
        await asyncio.wait_for(task, timeout=3.0)
    angle_s = [t for t, e in received if isinstance(e, TpdoPosition) and e.node_id == ANGLE]
    lift_s = [t for t, e in received if isinstance(e, TpdoPosition) and e.node_id == LIFT]
    assert [t for t in angle_s if 0.12 < t < 0.28]
    assert not [t for t in angle_s if 0.35 < t < 0.7]
    assert [t for t in angle_s if 0.75 < t < 1.0]
    assert [t for t in lift_s if 0.4 < t < 0.7]
