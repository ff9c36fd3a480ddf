"""The gateway end to end: simulated rig on a virtual CAN bus, fake EFORT robot on
loopback, a real model file; every refusal of interfaces §4 reached."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest

from compensation.rotations import matrix_from_zyz_deg, rotation_angle_deg
from drivers.can.plc_frames import PlcCommand
from drivers.efort.fake_robot import Faults
from drivers.sim.faults import ImplausibleValue, StalePdo
from tests.support.cli import lines, rodfeed
from tests.support.gateway_harness import finished, running_system, wait_for


async def test_full_feed_cycle_target_equals_predict(tmp_path: Path, model: Path) -> None:
    async with running_system(tmp_path, model=model) as system:
        assert await system.feed(PlcCommand.FEED, rod=5) == [0x00, 0x01, 0x02]
        record = system.gateway.history[-1]
        assert record.decision is not None
        sensors = record.decision.sensors
        received = system.robot.received[-1]
        assert received.command == 1
        sent, arrived = received.pose, record.arrived
    predicted = lines(
        rodfeed(
            "predict",
            model,
            "--height",
            repr(sensors.height_mm),
            "--translation",
            repr(sensors.translation_mm),
            "--angle",
            repr(sensors.angle_deg),
        )
    )[0]["corrected"]
    got = [sent.x_mm, sent.y_mm, sent.z_mm, sent.a_deg, sent.b_deg, sent.c_deg]
    # float32 on the wire: a few µm and micro-degrees.
    np.testing.assert_allclose(got[:3], [predicted[k] for k in "xyz"], atol=1e-3)
    angle = rotation_angle_deg(
        matrix_from_zyz_deg(np.array(got[3:])),
        matrix_from_zyz_deg(np.array([predicted[k] for k in "abc"])),
    )
    assert float(angle) < 1e-3
    assert arrived is not None


async def test_unload_is_the_same_cycle(tmp_path: Path, model: Path) -> None:
    async with running_system(tmp_path, model=model) as system:
        assert await system.feed(PlcCommand.UNLOAD) == [0x00, 0x01, 0x02]
        assert system.robot.received[-1].command == 2


@pytest.mark.parametrize(
    ("fault", "why"),
    [
        (Faults(estop=True), "emergency stop"),
        (Faults(manual_mode=True), "manual"),
        (Faults(servo_off=True), "servo"),
        (Faults(alarm="axis 3 overload"), "alarm"),
    ],
)
async def test_robot_not_ready_is_refused_and_nothing_moves(
    tmp_path: Path, model: Path, fault: Faults, why: str
) -> None:
    async with running_system(tmp_path, model=model, faults=fault) as system:
        assert await system.feed() == [0x83]
        assert system.robot.received == []
        assert why in system.gateway.history[-1].message.lower()


async def test_stale_sensor_is_refused(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, rig_faults=[StalePdo("translation", 1.0, 3600.0)]
    ) as system:
        await asyncio.sleep(1.3)
        assert await system.feed() == [0x81]
        assert "translation" in system.gateway.history[-1].message
        assert system.robot.received == []


async def test_implausible_value_is_refused(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, rig_faults=[ImplausibleValue("angle", 0.8, 3600.0, 150.0)]
    ) as system:
        await asyncio.sleep(1.0)
        assert await system.feed() == [0x85]


async def test_out_of_range_is_refused(tmp_path: Path, model: Path) -> None:
    async with running_system(tmp_path, model=model, at=(405.0, 0.0, 10.0)) as system:
        assert await system.feed() == [0x82]


async def test_no_model_is_no_compensation(tmp_path: Path) -> None:
    async with running_system(tmp_path, model=None) as system:
        assert await system.feed() == [0x84]
        assert system.gateway.state.value == "degraded"


async def test_robot_never_acknowledges(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, faults=Faults(never_acknowledge=True)
    ) as system:
        assert await system.feed() == [0x00, 0x86]
        assert len(system.robot.received) == 1


async def test_link_dropped_mid_handshake(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, faults=Faults(drop_mid_handshake=True)
    ) as system:
        answers = await system.feed()
        assert answers[-1] == 0x86
        assert len(system.robot.received) == 1
        # The robot may act on the unacknowledged target: no second one is written.
        system.robot.faults.drop_mid_handshake = False
        assert await system.feed() == [0x83]
        assert len(system.robot.received) == 1


async def test_abort_stops_waiting(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, faults=Faults(acknowledge_delay_ms=400)
    ) as system:
        seq, abort_seq = await system.abort_once_written()
        answers = await system.wait_answer(seq, finished)
        assert answers[-1] == 0x87
        assert system.answers_for(abort_seq) == [0x87]


async def test_retransmission_is_acted_on_once(tmp_path: Path, model: Path) -> None:
    async with running_system(tmp_path, model=model) as system:
        seq = await system.request(rod=3)
        await system.wait_answer(seq, finished)
        await system.request(rod=3, sequence=seq)
        await wait_for(lambda: len(system.answers_for(seq)) == 6, 3.0, "answers repeated")
        assert system.answers_for(seq) == [0x00, 0x01, 0x02] * 2
        assert len(system.robot.received) == 1


async def test_state_machine_names_its_state(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, faults=Faults(acknowledge_delay_ms=300)
    ) as system:
        assert system.gateway.state.value == "ready"
        seq = await system.request()
        await wait_for(lambda: system.gateway.state.value == "feeding", 2.0, "feeding")
        await system.wait_answer(seq, finished)
        await wait_for(lambda: system.gateway.state.value == "ready", 2.0, "ready again")
        system.robot.faults.estop = True
        await wait_for(lambda: system.gateway.state.value == "degraded", 2.0, "degraded")
        state = system.gateway.state_json()
        assert state["robot"]["estop"] is True
        assert set(state["sensors"]) == {"lift", "translation", "angle"}
        json.dumps(state)


@pytest.mark.vcan
async def test_full_feed_cycle_on_socketcan_vcan(tmp_path: Path, model: Path) -> None:
    from drivers.can.vcan import vcan_available  # noqa: PLC0415

    if not vcan_available("vcan0"):
        pytest.skip("no vcan0 here; tests/uml/run-vcan-tests.sh runs these in user-mode Linux")

    async with running_system(
        tmp_path, model=model, interface="socketcan", channel="vcan0"
    ) as system:
        assert await system.feed(PlcCommand.FEED) == [0x00, 0x01, 0x02]
        seq = await system.request(rod=2)
        await system.wait_answer(seq, finished)
        await system.request(rod=2, sequence=seq)
        await wait_for(lambda: len(system.answers_for(seq)) == 6, 3.0, "answers repeated")
        assert len(system.robot.received) == 2


async def test_a_replaced_sensor_is_refused_until_zeroed(tmp_path: Path, model: Path) -> None:
    extra = (
        "[sensors.angle]\nreplaced_at = 2026-01-01\n[maintenance]\nlast_reassembly = 2026-01-01\n"
    )
    async with running_system(tmp_path, model=model, extra_config=extra) as system:
        warnings, blocking = system.gateway.calibration_problems()
        assert "angle" in blocking
        assert "lift" in warnings  # never zeroed since the reassembly
        assert await system.feed() == [0x85]
        assert "replaced" in system.gateway.history[-1].message
        assert system.gateway.state.value == "degraded"
        reading = system.gateway.tracker.snapshot(time.monotonic()).angle
        await system.gateway.zero("angle", float(reading.value))
        assert "angle" not in system.gateway.calibration_problems()[1]
        assert await system.feed() == [0x00, 0x01, 0x02]


async def test_teach_then_refit_without_enough_points_is_an_error(tmp_path: Path) -> None:
    from gateway.service.root import GatewayCommandError  # noqa: PLC0415

    async with running_system(tmp_path, model=None) as system:
        point = await system.gateway.teach("first")
        assert point["label"] == "first"
        with pytest.raises(GatewayCommandError, match="refit failed"):
            await system.gateway.teach("second", refit=True)
        rows = (Path(system.config.paths.state_dir) / "teach.csv").read_text().splitlines()
        assert len(rows) == 3  # header and both points, whatever the refit said
