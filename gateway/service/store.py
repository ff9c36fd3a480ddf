"""The gateway's durable state in `[paths] state_dir`: zero points, taught poses, health.

* ``calibration.json``: the zero point each `zero` command recorded, per sensor;
* ``teach.csv``: every taught pose, appended (interfaces §3);
* ``health.json``: what `rodfeed health` (the container's health check) reads.

These are the gateway's own files: each is read only if it is a regular file at its
path (a symbolic link or a FIFO planted there is refused, naming the path) and no
larger than its limit (`MAX_CALIBRATION_BYTES`, `MAX_HEALTH_BYTES`; the teaching file
`compensation.teaching.MAX_TEACHING_BYTES`). Writes never go through a link
(`drivers.files`): the calibration records and the health file are replaced by a
rename, which replaces a planted link; an append to a teaching file that is a link is
refused.

Read defensively (interfaces §14): a corrupt or malformed file never raises out of a
read. It is reported (`CalibrationRecords.problem`, naming the file and what is wrong),
left exactly as it is, and what needs it is refused by the caller. Writes keep the files
valid: the calibration records are replaced atomically (temporary file, fsync, rename),
a taught pose is appended only as a row that keeps the teaching file valid (its header
checked, a missing final newline added first, every value finite) and is fsynced before
`append_taught` returns. A write that cannot keep a file valid raises `CommandError` and
writes nothing.

All of this is blocking file I/O: the gateway runs it on its persistence task, in a
thread, one job at a time.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError

from compensation.errors import TeachingDataError
from compensation.finite_json import dumps
from compensation.teaching import MAX_TEACHING_BYTES, teaching_append_text
from config.base import SensorName
from config.schema import SensorsConfig
from drivers.can.devices import DeviceIdentity
from drivers.files import FileStoreError, append_durable, read_text, write_atomic
from gateway.errors import CommandError
from gateway.service.bounded import fit

CALIBRATION_FILE = "calibration.json"
TEACHING_FILE = "teach.csv"
HEALTH_FILE = "health.json"
TEACH_EXTRA_COLUMNS = ("label", "taught_at")
# Three records of a few hundred bytes each: far more than that is no calibration file.
MAX_CALIBRATION_BYTES = 64 << 10
# One line of state, reasons and a time.
MAX_HEALTH_BYTES = 64 << 10
# The reasons a health file carries, at most (its JSON): however long a reason (a model
# problem quoting a path and a validation error), `rodfeed health` can read the file.
HEALTH_WHY_BYTES = 16 << 10
_T = TypeVar("_T")

Count = Annotated[int, Field(ge=-(2**31), le=2**31 - 1, strict=True)]
Value = Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]
# An UNSIGNED32 of the CANopen identity object (0x1018).
Unsigned32 = Annotated[int, Field(ge=0, le=0xFFFF_FFFF, strict=True)]


class ZeroRecord(BaseModel):
    """One sensor's zero point as the `zero` command recorded it, with the identity of
    the node it was taken on (interfaces §9; absent in files written before, or when
    the node was not identified)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    zero_count: Count
    zero_value: Value
    zeroed_at: Annotated[str, Field(min_length=10, max_length=64)]
    previous_zero_count: Count | None = None
    previous_zero_value: Value | None = None
    vendor_id: Unsigned32 | None = None
    product_code: Unsigned32 | None = None
    revision: Unsigned32 | None = None
    serial_number: Unsigned32 | None = None


def identity_fields(identity: DeviceIdentity | None) -> dict[str, int | None]:
    """The identity fields of a `ZeroRecord` for the node zeroed (none: not identified)."""
    if identity is None:
        return {}
    return {
        "vendor_id": identity.vendor_id,
        "product_code": identity.product_code,
        "revision": identity.revision,
        "serial_number": identity.serial_number,
    }


class _CalibrationFile(RootModel[dict[SensorName, ZeroRecord]]):
    pass


@dataclass(frozen=True)
class CalibrationRecords:
    """The records that could be read, and why the file cannot be used, if it cannot."""

    records: dict[SensorName, ZeroRecord]
    problem: str | None = None


def _first_error(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "(top level)"
    return f"{where}: {first['msg']}"


def read_teaching_file(path: Path) -> str:
    """The gateway's teaching file, as its own files are read (see the module)."""
    return read_text(path, max_bytes=MAX_TEACHING_BYTES, regular_only=True, follow_links=False)


class StateStore:
    """The files of `state_dir`; every method is blocking I/O."""

    def __init__(self, state_dir: Path | str, sensors: SensorsConfig | None = None) -> None:
        self.state_dir = Path(state_dir)
        self._sensors = sensors

    @property
    def calibration_path(self) -> Path:
        return self.state_dir / CALIBRATION_FILE

    @property
    def teaching_path(self) -> Path:
        return self.state_dir / TEACHING_FILE

    @property
    def health_path(self) -> Path:
        return self.state_dir / HEALTH_FILE

    def prepare(self) -> None:
        self.state_dir.mkdir(parents=True, exist_ok=True)

    # -- zero points -------------------------------------------------------------------

    def read_calibration(self) -> CalibrationRecords:
        path = self.calibration_path
        if not os.path.lexists(path):
            return CalibrationRecords({})
        try:
            text = read_text(
                path, max_bytes=MAX_CALIBRATION_BYTES, regular_only=True, follow_links=False
            )
        except FileStoreError as exc:
            return CalibrationRecords({}, f"{exc}; the zero points recorded there are unknown")
        try:
            records = _CalibrationFile.model_validate_json(text).root
        except ValidationError as exc:
            return CalibrationRecords(
                {},
                f"{path} is not a valid calibration record ({_first_error(exc)}); the zero "
                "points recorded there are unknown. Fix the file or move it away, then reload",
            )
        return CalibrationRecords(dict(records))

    def record_zero(self, sensor: SensorName, record: ZeroRecord) -> None:
        """Replace `sensor`'s record atomically; refused while the file is unusable."""
        current = self.read_calibration()
        if current.problem is not None:
            raise CommandError(f"cannot record the zero point: {current.problem}")
        records = {**current.records, sensor: record}
        text = _CalibrationFile(records).model_dump_json(indent=2) + "\n"
        write_atomic(self.calibration_path, text)

    # -- taught poses ------------------------------------------------------------------

    def append_taught(
        self, sensors: Sequence[float], pose: Sequence[float], *, label: str, taught_at: str
    ) -> None:
        """Append one taught pose as a row that keeps the teaching file valid, fsynced."""
        path = self.teaching_path
        try:
            existing = read_teaching_file(path) if os.path.lexists(path) else None
        except FileStoreError as exc:
            raise CommandError(f"cannot teach: {exc}") from exc
        try:
            text = teaching_append_text(
                existing,
                sensors,
                pose,
                {"label": label, "taught_at": taught_at},
                TEACH_EXTRA_COLUMNS,
                source=str(path),
                sensors_cfg=self._sensors,
            )
        except TeachingDataError as exc:
            raise CommandError(f"cannot teach: {exc}; nothing was written") from exc
        append_durable(path, text)

    # -- health ------------------------------------------------------------------------

    def write_health(self, state: str, why: str | None = None) -> None:
        """For `rodfeed health`: the state and that the loop is alive (not fsynced: it is
        rewritten every period, and flash wears)."""
        why = None if why is None else fit(why, HEALTH_WHY_BYTES, text_bytes=HEALTH_WHY_BYTES)
        health = {"state": state, "why": why, "pid": os.getpid(), "time": time.time()}
        write_atomic(self.health_path, dumps(health), durable=False)


# The health file's state once `rodfeed run` has stopped cleanly (not a GatewayState: the
# gateway is not there to be in one).
HEALTH_STOPPED = "stopped"
# States of the health file `rodfeed health` calls unhealthy, whatever its age.
UNHEALTHY_STATES = frozenset({"fault", "stopping", HEALTH_STOPPED})


def read_health(path: Path) -> dict[str, Any]:
    """The health file, checked: a dict with a finite `time` and, if any, a text
    `state`; ValueError otherwise."""
    try:
        health = json.loads(
            read_text(path, max_bytes=MAX_HEALTH_BYTES, regular_only=True, follow_links=False)
        )
    except FileStoreError as exc:
        raise ValueError(str(exc)) from exc
    except (ValueError, RecursionError) as exc:  # not UTF-8, not JSON, nested, 5000 digits
        raise ValueError(f"{path}: not a health file: {exc}") from exc
    stamp = health.get("time") if isinstance(health, dict) else None
    if not isinstance(stamp, int | float) or isinstance(stamp, bool):
        raise ValueError(f"{path}: not a health file")
    try:
        finite = math.isfinite(float(stamp))
    except OverflowError:
        finite = False
    if not finite:
        raise ValueError(f"{path}: its time is not a finite number")
    if not isinstance(health.get("state", ""), str):  # a list would not even compare
        raise ValueError(f"{path}: its state is not a text")
    return dict(health)


class Persistence:
    """The persistence task: blocking file jobs run one at a time, in order, in a thread,
    so that a taught pose and a zero point reach the disk in the order they were asked
    for, and the event loop never waits on the disk."""

    def __init__(self) -> None:
        self._jobs: asyncio.Queue[tuple[Callable[[], Any], asyncio.Future[Any]]] = asyncio.Queue()

    async def __call__(self, job: Callable[[], _T]) -> _T:
        """Run `job` on the persistence task; its result, or its exception."""
        done: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        await self._jobs.put((job, done))
        result: _T = await done
        return result

    async def run(self) -> None:
        while True:
            job, done = await self._jobs.get()
            try:
                result = await asyncio.to_thread(job)
            except Exception as exc:  # handed to the waiting command, which answers it
                if not done.done():
                    done.set_exception(exc)
            else:
                if not done.done():
                    done.set_result(result)
            finally:
                self._jobs.task_done()

    async def drain(self, timeout_s: float) -> None:
        """Wait until every job asked for so far is done (at a clean stop)."""
        async with asyncio.timeout(timeout_s):
            await self._jobs.join()
