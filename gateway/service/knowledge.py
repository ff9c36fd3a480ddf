"""What the gateway knows of its rig besides the live links: the compensation model in
use and the sensors' zero points, each with the reason it cannot be used, if it cannot.

`read_model` is blocking (it reads and checks the model file, and its signature when
`[compensation] model_key_file` is set; the service runs it in a thread when the daemon
is already serving); `ZeroPoints` applies recorded zero points to
the encoder tracker and says which sensors' calibration is old (a warning) or unknown
(blocking feeds: 0x85), by the paper's field lessons (method §2).
"""

from __future__ import annotations

import datetime as dt
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from compensation.errors import CompensationError
from config.base import SENSOR_NAMES, SensorName
from config.schema import RodfeedConfig
from drivers.can.encoders import EncoderTracker
from drivers.files import FileStoreError
from gateway.service.store import CalibrationRecords, ZeroRecord
from gateway.shared.models import Predictor, checked_predictor, load_document, read_model_document


@dataclass(frozen=True)
class LoadedModel:
    """The model in use (None: feeds are refused 0x84 with `problem`)."""

    predictor: Predictor | None
    info: dict[str, Any] | None
    problem: str | None

    @classmethod
    def none_yet(cls) -> LoadedModel:
        return cls(None, None, "no compensation model loaded yet")


def read_model(config: RodfeedConfig) -> LoadedModel:
    """The configured model, after every check of interfaces §14; blocking."""
    path = Path(config.compensation.model)
    if not os.path.lexists(path):
        return LoadedModel(None, None, f"no compensation model at {path}")
    try:
        # Read once: the predictor and what `state` says of it are of the same text.
        document = read_model_document(config, path, regular_only=True)
        model = load_document(config, document, str(path))
        predictor = checked_predictor(config, model, str(path))
    except (CompensationError, FileStoreError, ValueError) as exc:
        return LoadedModel(None, None, f"compensation model not used: {exc}")
    info = {
        "path": str(path),
        "method": document.method,
        "id": document.content_sha256[:12],
        "created_at": document.created_at,
    }
    return LoadedModel(predictor, info, None)


@dataclass
class ZeroPoints:
    """Zero points recorded by `zero` commands, over the configured ones."""

    config: RodfeedConfig
    tracker: EncoderTracker
    zeroed_at: dict[str, str] = field(default_factory=dict)
    # The serial number of the node each sensor was last zeroed on (interfaces §9).
    zeroed_serial: dict[str, int | None] = field(default_factory=dict)
    problem: str | None = None  # the calibration file cannot be used

    def use(self, loaded: CalibrationRecords) -> None:
        """Apply the records read; a file that cannot be read blocks feeds (its zero
        points are unknown) and stays as it is."""
        self.problem = loaded.problem
        if loaded.problem is not None:
            return
        for name, record in loaded.records.items():
            self.apply(name, record)

    def apply(self, name: SensorName, record: ZeroRecord) -> None:
        sensor = self.tracker.calibration(name).model_copy(
            update={"zero_count": record.zero_count, "zero_value": record.zero_value}
        )
        self.tracker.set_calibration(name, sensor)
        self.zeroed_at[name] = record.zeroed_at
        # A zero point belongs to the device it was taken on (None: not identified then).
        self.zeroed_serial[name] = record.serial_number

    def problems(self, today: dt.date) -> tuple[dict[str, str], dict[str, str]]:
        """(warnings, blocking) per sensor: old zero points; replaced and never zeroed,
        by the configuration's `replaced_at` or by a serial number other than the one
        the sensor was last zeroed on; an unreadable calibration file blocks every
        sensor."""
        warnings: dict[str, str] = {}
        blocking: dict[str, str] = {}
        if self.problem is not None:
            blocking["calibration"] = self.problem
        maintenance = self.config.maintenance
        for name in SENSOR_NAMES:
            sensor = getattr(self.config.sensors, name)
            last = _date_of(self.zeroed_at.get(name)) or sensor.last_calibrated
            zeroed_serial = self.zeroed_serial.get(name)
            identity = self.tracker.identity(name)
            serial = None if identity is None else identity.serial_number
            if zeroed_serial is not None and serial is not None and serial != zeroed_serial:
                blocking[name] = (
                    f"{name} sensor was replaced: its serial number is {serial}, it was "
                    f"zeroed on serial {zeroed_serial} ({self.zeroed_at.get(name)}); zero it"
                )
            elif sensor.replaced_at is not None and (last is None or last < sensor.replaced_at):
                blocking[name] = (
                    f"{name} sensor was replaced on {sensor.replaced_at} and has "
                    "not been zeroed since"
                )
            elif last is None:
                warnings[name] = f"{name} sensor: no calibration date recorded"
            elif maintenance.last_reassembly is not None and last < maintenance.last_reassembly:
                warnings[name] = (
                    f"{name} sensor zeroed {last}, before the rig was reassembled "
                    f"on {maintenance.last_reassembly}: zero it again"
                )
            elif (today - last).days > maintenance.calibration_max_age_days:
                warnings[name] = f"{name} sensor calibration is {(today - last).days} days old"
        return warnings, blocking


def _date_of(text: str | None) -> dt.date | None:
    if not text:
        return None
    try:
        return dt.date.fromisoformat(text[:10])
    except ValueError:
        return None
