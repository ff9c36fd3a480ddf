"""Interfaces §14: each defect the first safety review found, end to end, and what now.

The system is the real one: the gateway on a python-can `virtual` bus, the simulated
rig's encoders and PLC on the same bus, the fake EFORT robot on loopback (Modbus TCP
and the status telegram), a real Mosquitto where MQTT is involved, real files.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import math
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from compensation.model_file import content_checksum
from compensation.teaching import TEACHING_COLUMNS, parse_teaching_csv
from drivers.can.canopen_frames import encode_tpdo
from drivers.can.frames import CanLayout
from drivers.can.plc_frames import PlcCommand
from drivers.efort.fake_robot import Faults
from drivers.efort.telegram import Pose
from drivers.mqtt import MqttLink
from drivers.mqtt.commands import sign
from gateway.errors import CommandError
from tests.support.broker import Broker, Observer
from tests.support.cli import INTERIOR, lines, rodfeed
from tests.support.gateway_harness import finished, running_system, wait_for

RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"
KEY = b"a-shared-secret-of-the-mine-0123456789"


# -- 1. an abort ends the request in progress and every queued one ------------------------


async def test_an_abort_ends_the_queued_requests_too(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, faults=Faults(acknowledge_delay_ms=1000)
    ) as system:
        first = await system.request(rod=1)
        await wait_for(lambda: len(system.robot.received) == 1, 3.0, "first target")
        second = await system.request(rod=2)
        await asyncio.sleep(0.3)
        abort = await system.request(PlcCommand.ABORT)
        assert (await system.wait_answer(first, finished))[-1] == 0x87
        assert await system.wait_answer(second, finished) == [0x87]
        assert system.answers_for(abort) == [0x87]
        await asyncio.sleep(1.5)  # the first target's late acknowledgement comes and goes
        assert [r.pose.x_mm for r in system.robot.received] == [system.robot.received[0].pose.x_mm]
        assert len(system.robot.received) == 1  # nothing for the request queued behind


# -- 2. a model's numbers are bounded -----------------------------------------------------


def _shifted_model(model: Path, tmp_path: Path, shift_mm: float, *, resign: bool) -> Path:
    document = json.loads(model.read_text())
    for line in document["parameters"]["lines"]:
        line["position"]["translation"][0] += shift_mm
    if resign:
        document["content_sha256"] = content_checksum(document)
    path = tmp_path / f"shifted-{shift_mm:g}-{resign}.json"
    path.write_text(json.dumps(document))
    return path


@pytest.mark.parametrize(("shift_mm", "resign"), [(1e6, False), (1e6, True), (1e300, True)])
def test_a_model_beyond_the_limits_is_refused_by_predict(
    tmp_path: Path, model: Path, shift_mm: float, resign: bool
) -> None:
    path = _shifted_model(model, tmp_path, shift_mm, resign=resign)
    result = rodfeed("predict", path, *INTERIOR, check=False)
    assert result.returncode == 2, result.stdout
    assert result.stdout == ""
    expected = "target limit" if resign else "does not match the content"
    assert expected in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


async def test_a_model_beyond_the_limits_never_reaches_the_robot(
    tmp_path: Path, model: Path
) -> None:
    path = _shifted_model(model, tmp_path, 1e6, resign=True)

    async with running_system(tmp_path, model=path) as system:
        assert await system.feed() == [0x84]
        assert system.robot.received == []
        assert system.gateway.state.value == "degraded"
        why = system.gateway.state_json()["why"]
        assert any("target limit" in reason for reason in why), why
        # The service is alive and answers the next request as well.
        assert await system.feed() == [0x84]


# -- 3. a malformed calibration.json never stops the service -----------------------------

BAD_CALIBRATIONS = {
    "missing zero_count": '{"lift": {"zero_value": 150.0, "zeroed_at": "2026-12-01T00:00:00"}}',
    "a list": "[1, 2, 3]",
    "NaN": '{"lift": {"zero_count": 1, "zero_value": NaN, "zeroed_at": "2026-12-01T00:00:00"}}',
    "text": "the cat sat on the keyboard",
    "nested": "[" * 60_000,
}


@pytest.mark.parametrize("kind", sorted(BAD_CALIBRATIONS))
async def test_a_malformed_calibration_file_degrades_and_is_kept(
    tmp_path: Path, model: Path, kind: str
) -> None:
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    calibration = state_dir / "calibration.json"
    calibration.write_text(BAD_CALIBRATIONS[kind])
    before = calibration.read_bytes()

    async with running_system(tmp_path, model=model) as system:
        assert await system.feed() == [0x85]
        assert "calibration.json" in system.gateway.history[-1].message
        assert system.robot.received == []
        assert system.gateway.state.value == "degraded"
        with pytest.raises(CommandError, match=r"calibration\.json"):
            await system.gateway.zero("lift", 150.0)
        # A reload reads it again and keeps running.
        result = await system.gateway.reload()
        assert "calibration.json" in (result["calibration_problem"] or "")
        assert system.gateway.state.value == "degraded"
        # Fixed by the operator: the next reload makes the rig ready again.
        calibration.unlink()
        await system.gateway.reload()
        assert await system.feed() == [0x00, 0x01, 0x02]
    assert not calibration.exists() or calibration.read_bytes() == before


# -- 4 and 5: MQTT commands --------------------------------------------------------------


def _result(observer: Observer, name: str, command_id: Any) -> dict[str, Any] | None:
    for message in observer.on(f"{BASE}/cmd/{name}/result"):
        body = json.loads(message.payload)
        if body.get("id") == command_id:
            return dict(body)
    return None


async def _answer(observer: Observer, name: str, command_id: Any) -> dict[str, Any]:
    await observer.wait_for(
        lambda _: _result(observer, name, command_id) is not None, 10.0, f"{name} {command_id}"
    )
    result = _result(observer, name, command_id)
    assert result is not None
    return result


async def test_a_deeply_nested_retained_payload_cannot_stop_the_reader(
    tmp_path: Path, broker: Broker
) -> None:
    link = MqttLink(broker.mqtt_config(allow_commissioning_commands=True), RIG)
    with Observer(broker).connect(f"{BASE}/cmd/+/result") as observer:
        observer.publish(f"{BASE}/cmd/zero", b"[" * 60_000, retain=True)
        async with running_system(tmp_path, model=None, mqtt=link):
            await observer.wait_for(
                lambda ms: any(b"nested deeper" in m.payload for m in ms), 10.0, "refusal"
            )
            observer.publish(f"{BASE}/cmd/abort", json.dumps({"id": "a1"}))
            assert (await _answer(observer, "abort", "a1"))["ok"] is True
            observer.publish(f"{BASE}/cmd/zero", b"", retain=True)  # cleared
            observer.publish(f"{BASE}/cmd/reload", json.dumps({"id": "r1"}))
            assert (await _answer(observer, "reload", "r1"))["ok"] is True
            assert link.connected


async def test_state_changing_commands_are_off_by_default(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    link = MqttLink(broker.mqtt_config(), RIG)
    with Observer(broker).connect(f"{BASE}/cmd/+/result") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await wait_for(lambda: link.connected, 5.0, "link")
            for n, (name, fields) in enumerate(
                [
                    ("zero", {"sensor": "lift", "value": 200.0}),
                    ("teach", {"label": "x"}),
                    ("refit", {}),
                    ("reload", {}),
                ]
            ):
                observer.publish(f"{BASE}/cmd/{name}", json.dumps({"id": n, **fields}))
                answer = await _answer(observer, name, n)
                assert answer["ok"] is False
                assert "allow_commissioning_commands" in answer["error"]
            state_dir = Path(system.config.paths.state_dir)
            assert not (state_dir / "calibration.json").exists()
            assert not (state_dir / "teach.csv").exists()
            assert await system.feed() == [0x00, 0x01, 0x02]
            assert system.gateway.history[-1].decision is not None
            lift = system.gateway.history[-1].decision.sensors.height_mm
            assert lift == pytest.approx(150.0, abs=0.1)  # not moved by 50 mm


def _signed(name: str, fields: dict[str, Any], *, key: bytes = KEY, **kw: Any) -> dict[str, Any]:
    now = kw.pop("now", dt.datetime.now(dt.UTC))
    nonce = kw.pop("nonce", uuid.uuid4().hex)
    return sign(name, fields, key, rig=RIG, now=now, nonce=nonce)


async def test_with_a_key_only_signed_commands_are_carried_out(
    tmp_path: Path, model: Path, broker_factory: Any
) -> None:
    secured = broker_factory(credentials=("rig", "s3cret"))
    key_file = tmp_path / "command.key"
    key_file.write_bytes(KEY + b"\n")
    config = secured.mqtt_config(
        allow_commissioning_commands=True,
        allow_motion_commands=True,
        command_key_file=str(key_file),
    )

    link = MqttLink(config, RIG)
    with Observer(secured).connect(f"{BASE}/cmd/+/result") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await wait_for(lambda: link.connected, 5.0, "link")
            publish = observer.publish
            publish(f"{BASE}/cmd/zero", json.dumps({"id": 1, "sensor": "lift", "value": 150}))
            assert "must be signed" in (await _answer(observer, "zero", 1))["error"]
            good = _signed("zero", {"id": 2, "sensor": "lift", "value": 150.0})
            publish(f"{BASE}/cmd/zero", json.dumps(good))
            assert (await _answer(observer, "zero", 2))["ok"] is True
            publish(f"{BASE}/cmd/zero", json.dumps({**good, "id": 2}))  # replayed
            replay = await observer.wait_for(
                lambda ms: sum(m.topic.endswith("zero/result") for m in ms) >= 3, 10.0, "3"
            )
            assert "used before" in json.loads(replay[-1].payload)["error"]
            stale = _signed(
                "zero",
                {"id": 3, "sensor": "lift", "value": 150.0},
                now=dt.datetime.now(dt.UTC) - dt.timedelta(seconds=90),
            )
            publish(f"{BASE}/cmd/zero", json.dumps(stale))
            assert "off the gateway's clock" in (await _answer(observer, "zero", 3))["error"]
            forged = _signed("zero", {"id": 4, "sensor": "lift", "value": 1.0}, key=b"x" * 32)
            publish(f"{BASE}/cmd/zero", json.dumps(forged))
            assert "does not match" in (await _answer(observer, "zero", 4))["error"]
            moved = _signed("feed", {"id": 5, "rod": 1})
            publish(f"{BASE}/cmd/unload", json.dumps({**moved, "id": 5}))
            assert "must name itself" in (await _answer(observer, "unload", 5))["error"]
            publish(f"{BASE}/cmd/feed", json.dumps({"id": 6, "rod": 1}))
            assert "must be signed" in (await _answer(observer, "feed", 6))["error"]
            assert system.robot.received == []
            publish(f"{BASE}/cmd/feed", json.dumps(_signed("feed", {"id": 7, "rod": 1})))
            placed = await _answer(observer, "feed", 7)
            assert placed["ok"] is True, placed
            assert len(system.robot.received) == 1
            publish(f"{BASE}/cmd/abort", json.dumps({"id": 8}))  # abort needs no signature
            assert (await _answer(observer, "abort", 8))["ok"] is True


# -- 6. teaching keeps the file valid ------------------------------------------------------


@pytest.mark.parametrize("x_mm", [math.nan, 1e30])
async def test_a_bad_pose_is_never_taught(tmp_path: Path, x_mm: float) -> None:
    async with running_system(tmp_path, model=None) as system:
        system.robot.pose = Pose(x_mm, 1345.0, 900.0, 0.0, 160.0, -90.0)
        await asyncio.sleep(0.2)
        with pytest.raises(CommandError, match="cannot teach"):
            await system.gateway.teach("bad")
        assert not (Path(system.config.paths.state_dir) / "teach.csv").exists()


@pytest.mark.parametrize(
    "existing",
    [
        ",".join(TEACHING_COLUMNS) + "\n150.0,0.0,25.0,1.0,1345.0,900.0,0.0,155.0,-90.0\n",
        ",".join(TEACHING_COLUMNS) + "\n150.0,0.0,25.0,1.0,1345.0,900.0,0.0,155.0,-90.0",
        ",".join((*TEACHING_COLUMNS, "label", "taught_at")) + "\n",
    ],
    ids=["documented-9-columns", "no-final-newline", "header-only"],
)
async def test_teaching_appends_rows_that_keep_the_file_valid(
    tmp_path: Path, existing: str
) -> None:
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    teach = state_dir / "teach.csv"
    teach.write_text(existing)

    async with running_system(tmp_path, model=None) as system:
        await system.gateway.teach("p1")
        await system.gateway.teach("p2")
    text = teach.read_text()
    assert text.startswith(existing)
    teaching = parse_teaching_csv(text)
    assert len(teaching) == existing.count("\n") - 1 + (not existing.endswith("\n")) + 2


async def test_a_corrupt_teaching_file_is_refused_and_kept(tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    teach = state_dir / "teach.csv"
    teach.write_text(",".join(TEACHING_COLUMNS) + "\n1,2,oops,4,5,6,7,8,9\n")
    before = teach.read_bytes()

    async with running_system(tmp_path, model=None) as system:
        with pytest.raises(CommandError, match=r"teach\.csv:2"):
            await system.gateway.teach("p1")
    assert teach.read_bytes() == before


# -- 7. a stuck handshake ends ------------------------------------------------------------


@pytest.mark.parametrize("fault", ["never_acknowledge", "drop_mid_handshake"])
async def test_one_unacknowledged_target_does_not_lock_out_later_feeds(
    tmp_path: Path, model: Path, fault: str
) -> None:
    async with running_system(tmp_path, model=model, faults=Faults(**{fault: True})) as system:
        assert (await system.feed())[-1] == 0x86
        assert system.gateway.state.value == "degraded"
        assert any("never acknowledged" in w for w in system.gateway.state_json()["why"])
        await system.robot.set_faults(**{fault: False})
        # Idle for an acknowledgement timeout (600 ms here): the sequence is abandoned.
        await wait_for(lambda: system.gateway.state.value == "ready", 5.0, "ready again")
        assert await system.feed() == [0x00, 0x01, 0x02]
        assert len(system.robot.received) == 2


async def test_an_abort_abandons_a_stuck_handshake(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path, model=model, faults=Faults(never_acknowledge=True)
    ) as system:
        assert (await system.feed())[-1] == 0x86
        await system.robot.set_faults(never_acknowledge=False)
        await system.request(PlcCommand.ABORT)
        await wait_for(lambda: system.gateway.state.value == "ready", 2.0, "ready")
        assert await system.feed() == [0x00, 0x01, 0x02]


# -- 8. a single encoder jump is not believed ---------------------------------------------


async def test_a_single_encoder_jump_is_implausible_until_readings_agree(
    tmp_path: Path, model: Path
) -> None:
    async with running_system(tmp_path, model=model) as system:
        layout = CanLayout.from_config(system.config.can, system.config.sensors)
        lift = system.config.sensors.lift
        count = round((350.0 - lift.zero_value) / lift.coefficient) + lift.zero_count
        await system.rig_port.send(encode_tpdo(lift.node_id, count, layout))
        assert await system.feed() == [0x85]
        assert "jumped" in system.gateway.history[-1].message
        assert system.robot.received == []
        # The rig's own PDOs agree again after stale_after_cycles readings.
        await wait_for(lambda: system.gateway.state.value == "ready", 3.0, "believed")
        assert await system.feed() == [0x00, 0x01, 0x02]
        assert system.gateway.history[-1].decision is not None
        height = system.gateway.history[-1].decision.sensors.height_mm
        assert height == pytest.approx(150.0, abs=0.1)


# -- 9. a full queue is busy, not "robot not ready" --------------------------------------


async def test_a_full_request_queue_is_answered_busy(tmp_path: Path, model: Path) -> None:
    async with running_system(
        tmp_path,
        model=model,
        faults=Faults(acknowledge_delay_ms=500),
        extra_config="max_queued_requests = 1\n",
    ) as system:
        first = await system.request()
        await wait_for(lambda: len(system.robot.received) == 1, 3.0, "first target")
        second = await system.request()
        third = await system.request()
        assert await system.wait_answer(third, finished) == [0x88]
        assert await system.wait_answer(first, finished) == [0x00, 0x01, 0x02]
        assert await system.wait_answer(second, finished) == [0x00, 0x01, 0x02]


def test_fit_never_overwrites_its_input(tmp_path: Path, model: Path) -> None:
    teach = tmp_path / "teach.csv"
    document = json.loads(model.read_text())
    assert document["method"] == "paper"
    teach.write_text(",".join(TEACHING_COLUMNS) + "\n1,2,3,4,5,6,7,8,9\n")
    before = teach.read_bytes()
    result = rodfeed("fit", teach, "--out", teach, check=False)
    assert result.returncode == 2
    assert "never overwrites its input" in result.stderr
    assert teach.read_bytes() == before
    assert lines(rodfeed("methods"))  # the CLI still answers


def test_a_service_with_broken_state_files_keeps_running(tmp_path: Path) -> None:
    """`rodfeed run` as systemd starts it: a malformed calibration file and a broken model
    give a degraded service that writes its health and stops cleanly, never exit 1."""
    import signal  # noqa: PLC0415
    import subprocess  # noqa: PLC0415

    from tests.support.cli import RODFEED  # noqa: PLC0415

    state = tmp_path / "state"
    state.mkdir()
    (state / "calibration.json").write_text("[1, 2, 3]")
    (state / "model.json").write_text("{not json")
    config = tmp_path / "rig.toml"
    config.write_text(
        f'[can]\ninterface = "virtual"\nchannel = "broken-{uuid.uuid4().hex}"\n'
        f'[robot]\nstatus_port = 9\nmodbus_port = 9\n[paths]\nstate_dir = "{state}"\n'
        f'[compensation]\nmodel = "{state / "model.json"}"\n'
    )
    process = subprocess.Popen(
        [RODFEED, "run", "--config", str(config)], stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 20
        health = state / "health.json"
        while not health.exists():
            assert process.poll() is None, process.communicate()[1]
            assert time.monotonic() < deadline, "no health file"
            time.sleep(0.1)
        assert json.loads(health.read_text())["state"] == "degraded"
        time.sleep(1.0)
        assert process.poll() is None
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=15)
    finally:
        process.kill()
    assert process.returncode == 0, err
    assert "Traceback" not in err
    assert (state / "calibration.json").read_text() == "[1, 2, 3]"
