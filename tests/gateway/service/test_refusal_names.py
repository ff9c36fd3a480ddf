"""An EMCY refusal is `sensor_emergency`, not `sensor_stale`: in the `refused` event, in
`state`'s last feed and in the metrics' `outcome` label; the PLC byte stays 0x81
(interfaces §4), and every other name is what it was."""

from __future__ import annotations

from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from config import RodfeedConfig
from drivers.can.canopen_frames import encode_emcy, encode_tpdo
from drivers.can.encoders import SensorHealth
from drivers.can.plc_frames import Outcome
from drivers.can.reducer import CanReducer
from drivers.sim.faults import ClearEmergency, RaiseEmergency
from gateway.service.feed import FeedPlanner
from gateway.shared import models
from gateway.telemetry.discovery import LAST_FEED_OPTIONS
from tests.support.gateway_harness import running_system, wait_for


def _plc_requests(page: bytes) -> dict[str, float]:
    return {
        sample.labels["outcome"]: sample.value
        for family in text_string_to_metric_families(page.decode())
        for sample in family.samples
        if sample.name == "rodfeed_plc_requests_total"
    }


async def test_an_emcy_refusal_is_named_sensor_emergency_live(tmp_path: Path, model: Path) -> None:
    async with running_system(tmp_path, model=model) as system:
        gateway = system.gateway
        await system.rig_commands.put(RaiseEmergency("translation", 0x4210, 0x09))
        await wait_for(lambda: bool(system.events_of("emergency")), 5.0, "the EMCY")
        assert await system.feed() == [0x81]
        (refused,) = system.events_of("refused")
        assert refused["reason"] == 0x81
        assert refused["reason_name"] == "sensor_emergency"
        last = gateway.state_json()["last_feed"]
        assert (last["outcome"], last["code"]) == ("sensor_emergency", 0x81)
        assert _plc_requests(gateway.metrics.page().body) == {"sensor_emergency": 1.0}
        await system.rig_commands.put(ClearEmergency("translation"))
        await wait_for(lambda: system.events_of("emergency")[-1]["active"] is False, 5.0, "reset")
        assert await system.feed() == [0x00, 0x01, 0x02]
        assert _plc_requests(gateway.metrics.page().body) == {
            "sensor_emergency": 1.0,
            "placed": 1.0,
        }


def test_only_the_emergency_has_a_name_of_its_own(config: RodfeedConfig, model: Path) -> None:
    for health in SensorHealth:
        outcome = health.refusal_outcome
        if health is SensorHealth.EMERGENCY:
            assert (outcome, health.refusal_name) == (Outcome.SENSOR_STALE, "sensor_emergency")
        else:
            assert health.refusal_name == (None if outcome is None else outcome.name.lower())
    # The decision carries it; a stale sensor is still sensor_stale.
    planner = FeedPlanner.from_config(config, models.load_predictor(config, model))
    reducer = CanReducer(config.can, config.sensors)
    reducer.start(0.0)
    stale = planner.decide(reducer.snapshot(0.0))
    assert (stale.reason, stale.reason_name) == (0x81, "sensor_stale")
    for node in (0x11, 0x12, 0x13):
        reducer.step(encode_tpdo(node, 100), 0.01)
    reducer.step(encode_emcy(0x11, 0x5000, 0x01), 0.02)
    emcy = planner.decide(reducer.snapshot(0.03))
    assert (emcy.reason, emcy.reason_name) == (0x81, "sensor_emergency")
    # Home Assistant's last-feed enum knows it.
    assert "sensor_emergency" in LAST_FEED_OPTIONS
    assert LAST_FEED_OPTIONS[: len(Outcome)] == [o.name.lower() for o in Outcome]
