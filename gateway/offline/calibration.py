"""`rodfeed calibrate`: a sensor's coefficient from two counts over a known span, and what
it makes of readings (interfaces §2)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from compensation.sensors import corrected_value, factory_error_percent, two_point_calibration
from config.schema import RodfeedConfig
from gateway.shared.inputs import BadInputError

SENSOR_ALIASES = {"lift": "lift", "height": "lift", "translation": "translation", "angle": "angle"}


def calibrate(
    config: RodfeedConfig,
    count_1: int,
    count_2: int,
    span: float,
    *,
    sensor: str | None = None,
    readings: Sequence[int] = (),
) -> dict[str, Any]:
    cal = two_point_calibration(count_1, count_2, span)
    out: dict[str, Any] = {"k": cal.coefficient, "counts": [count_1, count_2], "span": span}
    if sensor is None:
        if readings:
            raise BadInputError("--read needs --sensor (whose zero point and factory k to use)")
        return out
    name = SENSOR_ALIASES.get(sensor)
    if name is None:
        raise BadInputError(f"--sensor: unknown sensor {sensor!r} (lift, translation, angle)")
    cfg = getattr(config.sensors, name)
    out.update(
        sensor=name,
        unit=cfg.unit,
        factory_k=cfg.factory_coefficient,
        factory_error_percent=factory_error_percent(cfg.factory_coefficient, cal.coefficient),
        configured_k=cfg.coefficient,
    )
    if readings:
        factory = cfg.model_copy(update={"coefficient": cfg.factory_coefficient})
        corrected = cfg.model_copy(update={"coefficient": cal.coefficient})
        out["readings"] = [
            {
                "count": n,
                "factory_value": float(corrected_value(n, factory)),
                "corrected_value": float(corrected_value(n, corrected)),
            }
            for n in readings
        ]
    return out
