"""`CanopenMaster`: identify and configure the encoder nodes by SDO (interfaces §9).

For each `devices.Identify` the reducer asks for, `identify` reads the device type
(0x1000) and the identity (0x1018 subs 1-4), checks the serial (`devices.assess`), and
for a node that is used writes and reads back the heartbeat time (0x1017) and the TPDO1
event timer (0x1800 sub 5) unless `configure = false`; the answer is a
`devices.DeviceReport`, never an exception: what the node aborted and what it did not
answer is in the report.

canopen's SDO client blocks: each identification runs in a worker thread
(`asyncio.to_thread`), one at a time per node (an `asyncio.Lock` each, since one SDO
client serves one node), so the event loop, and with it every feed request, never
waits for a transfer. Its frames travel through `canopen_link.CanopenLink`; the
gateway's CAN task hands the SDO responses to `notify`.

canopen's exceptions are translated here (`SdoAbortError`, `SdoTimeoutError`) and end
as data in the report.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import canopen
from canopen.objectdictionary import ObjectDictionaryError, ODVariable

from config.base import SENSOR_NAMES
from drivers.can import CanError, CanopenEdsError, SdoAbortError, SdoError, SdoTimeoutError
from drivers.can.canopen_link import CanopenLink
from drivers.can.devices import (
    ABORT_TIMED_OUT,
    IDENTITY_READS,
    ConfigResult,
    ConfigWrite,
    DeviceIdentity,
    DevicePlan,
    DeviceReport,
    Identify,
    ObjectAbort,
    assess,
    describe_abort,
    device_plan,
    eds_path,
    object_name,
)
from drivers.lifecycle import AsyncLifecycle

if TYPE_CHECKING:
    from config.links import CanConfig
    from config.schema import SensorsConfig
    from drivers.can.bus import CanPort
    from drivers.can.frames import Frame

_T = TypeVar("_T")
# What canopen's client says when the node did not answer at all (else: a protocol error).
_NO_RESPONSE = "No SDO response"


def load_object_dictionary(node_id: int, eds: Path | None = None) -> canopen.ObjectDictionary:
    """The encoder's object dictionary for `node_id` ($NODEID in the EDS)."""
    path = eds or eds_path()
    try:
        return canopen.import_od(str(path), node_id)
    except (OSError, ObjectDictionaryError, ValueError, KeyError) as exc:
        raise CanopenEdsError(f"cannot read the encoder EDS {path}: {exc}") from exc


def _variable(od: canopen.ObjectDictionary, index: int, subindex: int) -> ODVariable:
    variable = od.get_variable(index, subindex)
    if variable is None:
        raise CanopenEdsError(f"the encoder EDS has no object {object_name(index, subindex)}")
    return variable


class CanopenMaster(AsyncLifecycle):
    """The CANopen master of the three encoder nodes, over the gateway's CAN port."""

    def __init__(
        self,
        port: CanPort,
        can: CanConfig,
        sensors: SensorsConfig,
        *,
        eds: Path | None = None,
    ) -> None:
        self._timeout_s = can.sdo_timeout_ms / 1000.0
        # A worker waits for its frame to go out at most as long as for an answer.
        self._link = CanopenLink(port, send_timeout_s=max(self._timeout_s, 0.1))
        self._plans: dict[int, DevicePlan] = {}
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        for name in SENSOR_NAMES:
            sensor = getattr(sensors, name)
            plan = device_plan(name, sensor, can)
            self._plans[plan.node_id] = plan
            node = canopen.RemoteNode(plan.node_id, load_object_dictionary(plan.node_id, eds))
            # One try per request: a node that does not answer in sdo_timeout_ms is
            # reported (and the next start-up step is not held up twice as long).
            node.sdo.RESPONSE_TIMEOUT = self._timeout_s
            node.sdo.MAX_RETRIES = 1
            self._nodes[plan.node_id] = node
        self.in_flight = 0  # identifications running (for tests and diagnostics)
        self.reports: list[DeviceReport] = []

    @property
    def plans(self) -> dict[int, DevicePlan]:
        return dict(self._plans)

    async def _on_enter(self) -> None:
        await self._link.__aenter__()
        for node in self._nodes.values():
            self._link.network.add_node(node)
        self._locks = {node_id: asyncio.Lock() for node_id in self._nodes}

    async def _on_exit(self) -> None:
        await self._link.__aexit__(None, None, None)

    def notify(self, frame: Frame) -> None:
        """An SDO response (or any frame canopen must see), from the CAN task."""
        self._link.deliver(frame)

    async def identify(self, request: Identify) -> DeviceReport:
        """Identify and configure one node, in a worker thread; its report."""
        plan = self._plans[request.node_id]
        async with self._locks[request.node_id]:
            self.in_flight += 1
            try:
                report = await asyncio.to_thread(self._identify_blocking, plan)
            finally:
                self.in_flight -= 1
        report = replace(report, generation=request.generation)
        self.reports.append(report)
        return report

    # ------------------------------------------------------------ in the worker thread

    def _identify_blocking(self, plan: DevicePlan) -> DeviceReport:
        node = self._nodes[plan.node_id]
        started_s = time.perf_counter()
        values: dict[str, int] = {}
        aborts: list[ObjectAbort] = []
        for key, (index, subindex) in IDENTITY_READS:
            try:
                values[key] = self._read(node, index, subindex)
            except SdoAbortError as exc:
                aborts.append(ObjectAbort(index, subindex, exc.abort_code))
            except (SdoError, CanError) as exc:
                return DeviceReport(
                    plan.node_id,
                    0,
                    None,
                    unanswered=f"{object_name(index, subindex)}: {exc}",
                    read_aborts=tuple(aborts),
                    duration_s=time.perf_counter() - started_s,
                )
        identity = DeviceIdentity(**values)
        configured: tuple[ConfigResult, ...] = ()
        # A node that is not the one configured is left as it is.
        if assess(identity, plan.expected_serial).usable:
            configured = self._configure(node, plan.writes)
        return DeviceReport(
            plan.node_id,
            0,
            identity,
            read_aborts=tuple(aborts),
            configured=configured,
            duration_s=time.perf_counter() - started_s,
            unwritable=plan.unwritable,
        )

    def _configure(
        self, node: canopen.RemoteNode, writes: tuple[ConfigWrite, ...]
    ) -> tuple[ConfigResult, ...]:
        results: list[ConfigResult] = []
        for write in writes:
            try:
                self._write(node, write.index, write.subindex, write.value)
                read_back = self._read(node, write.index, write.subindex)
            except SdoAbortError as exc:
                results.append(
                    ConfigResult(write, abort_code=exc.abort_code, message=f"{exc}; used as it is")
                )
                continue
            except (SdoError, CanError) as exc:
                # No answer: the next write would wait as long again for nothing.
                results.append(
                    ConfigResult(write, abort_code=ABORT_TIMED_OUT, message=f"{exc}; used as it is")
                )
                break
            message = ""
            if read_back != write.value:
                message = f"wrote {write.value}, read back {read_back}; used as it is"
            results.append(ConfigResult(write, read_back=read_back, message=message))
        return tuple(results)

    def _read(self, node: canopen.RemoteNode, index: int, subindex: int) -> int:
        variable = _variable(node.object_dictionary, index, subindex)
        what = f"SDO read of {object_name(index, subindex)} from node {node.id:#04x}"
        data = self._transfer(lambda: node.sdo.upload(index, subindex), what)
        try:
            value = variable.decode_raw(data)
        except struct.error as exc:
            # The node answered, with a value of the wrong size: as good as an abort.
            raise SdoAbortError(
                f"{what}: {len(data)} bytes do not decode as {variable.name!r}", 0x0607_0010
            ) from exc
        if not isinstance(value, int):
            raise SdoAbortError(f"{what}: {value!r} is not a number", 0x0607_0010)
        return value

    def _write(self, node: canopen.RemoteNode, index: int, subindex: int, value: int) -> None:
        variable = _variable(node.object_dictionary, index, subindex)
        what = f"SDO write of {value} to {object_name(index, subindex)} of node {node.id:#04x}"
        data = variable.encode_raw(value)
        self._transfer(lambda: node.sdo.download(index, subindex, data), what)

    def _transfer(self, call: Callable[[], _T], what: str) -> _T:
        try:
            return call()
        except canopen.SdoAbortedError as exc:
            code = int(exc.code)
            raise SdoAbortError(f"{what} aborted: {describe_abort(code)}", code) from exc
        except canopen.SdoCommunicationError as exc:
            if _NO_RESPONSE in str(exc):
                raise SdoTimeoutError(
                    f"{what}: no answer within {self._timeout_s * 1000:.0f} ms"
                ) from exc
            raise SdoError(f"{what}: {exc}") from exc
