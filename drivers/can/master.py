"""`CanopenMaster`: identify and configure the encoder nodes by SDO (interfaces §9).

For each `devices.Identify` the reducer asks for, `identify` reads the device type
(0x1000), the identity (0x1018 subs 1-4) and the node's own errors (0x1001 error
register, 0x1003's newest entry where it has one), judges the node (`devices.assess`:
its profile against the EDS's, its serial against the configuration), and for a node
that is used writes and reads back the heartbeat time (0x1017) and the TPDO1 event timer
(0x1800 sub 5) unless `configure = false`. `check_errors` reads the errors alone (a node
that stays pre-operational after its start). The answer is a report, never an
exception: what the node aborted, did not answer or answered wrongly is in it.

Every transfer is bounded, whatever the node sends: it is an `sdo.SdoUpload` or
`sdo.SdoDownload` (at most `sdo.MAX_EXCHANGES` requests, `sdo.MAX_TRANSFER_BYTES`), each
answer awaited at most `can.sdo_timeout_ms` and the whole transfer at most
`MAX_EXCHANGES` times that; a transfer that outgrows its bound is aborted towards the
node (CiA 301 abort, with the object named). An identification makes at most
`devices.MAX_TRANSFERS` transfers and stops at the first answer that is not CiA 301's:
a node that answers garbage is asked nothing more.

canopen's SDO client blocks: each identification runs in a worker thread
(`asyncio.to_thread`), one at a time per node (an `asyncio.Lock` each, since one SDO
client serves one node), so the event loop, and with it every feed request, never
waits for a transfer. Its frames travel through `canopen_link.CanopenLink`; the
gateway's CAN task hands the SDO responses to `notify`, which passes them on only while
a transfer of that node runs (a node that floods its response id fills no queue).

canopen's exceptions are translated in one place (`canopen_link.canopen_errors`) and end
as data in the report.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import canopen
from canopen.objectdictionary import ObjectDictionaryError, ODVariable
from canopen.sdo.client import SdoClient

from config.base import SDO_RESPONSE_BASE, SENSOR_NAMES
from drivers.can import (
    CanError,
    CanopenEdsError,
    SdoAbortError,
    SdoBoundError,
    SdoError,
    SdoProtocolError,
    SdoTimeoutError,
)
from drivers.can.canopen_link import CanopenLink, canopen_errors, quiet_canopen_logs
from drivers.can.devices import (
    DEVICE_TYPE,
    ERROR_COUNT,
    ERROR_REGISTER,
    IDENTITY_READS,
    NEWEST_ERROR,
    ConfigResult,
    ConfigWrite,
    DeviceErrors,
    DeviceIdentity,
    DevicePlan,
    DeviceReport,
    ErrorsReport,
    Identify,
    ObjectAbort,
    ObjectFailure,
    assess,
    describe_abort,
    device_plan,
    eds_path,
    object_name,
)
from drivers.can.sdo import (
    ABORT_TIMED_OUT,
    MAX_EXCHANGES,
    SdoDownload,
    SdoFault,
    SdoNext,
    SdoNodeAbort,
    SdoUpload,
    SdoValue,
    abort_request,
)
from drivers.lifecycle import AsyncLifecycle

if TYPE_CHECKING:
    from config.links import CanConfig
    from config.schema import SensorsConfig
    from drivers.can.bus import CanPort
    from drivers.can.devices import CheckErrors
    from drivers.can.frames import Frame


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


def _bytes(count: int) -> str:
    return f"{count} byte" if count == 1 else f"{count} bytes"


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
        quiet_canopen_logs()
        self._timeout_s = can.sdo_timeout_ms / 1000.0
        # The whole transfer: every exchange it may take, each at the answer's bound.
        self.transfer_bound_s = MAX_EXCHANGES * self._timeout_s
        # A worker waits for its frame to go out at most as long as for an answer.
        self._link = CanopenLink(port, send_timeout_s=max(self._timeout_s, 0.1))
        self._plans: dict[int, DevicePlan] = {}
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self._device_types: dict[int, int | None] = {}
        for name in SENSOR_NAMES:
            sensor = getattr(sensors, name)
            plan = device_plan(name, sensor, can)
            self._plans[plan.node_id] = plan
            od = load_object_dictionary(plan.node_id, eds)
            default = _variable(od, *DEVICE_TYPE).default
            self._device_types[plan.node_id] = default if isinstance(default, int) else None
            self._nodes[plan.node_id] = canopen.RemoteNode(plan.node_id, od)
        # Nodes with a transfer running: only their SDO responses reach canopen.
        self._busy: set[int] = set()
        self.dropped_responses = 0  # SDO responses with no transfer of their node running
        self.in_flight = 0  # identifications running (for tests and diagnostics)
        self.reports: list[DeviceReport] = []

    @property
    def plans(self) -> dict[int, DevicePlan]:
        return dict(self._plans)

    def expected_device_type(self, node_id: int) -> int | None:
        """The EDS's device type (0x1000 default) for the node."""
        return self._device_types[node_id]

    async def _on_enter(self) -> None:
        await self._link.__aenter__()
        for node in self._nodes.values():
            self._link.network.add_node(node)
        self._locks = {node_id: asyncio.Lock() for node_id in self._nodes}

    async def _on_exit(self) -> None:
        await self._link.__aexit__(None, None, None)

    def notify(self, frame: Frame) -> None:
        """An SDO response, from the CAN task: to canopen's client if a transfer of its
        node runs, else dropped (and counted)."""
        if frame.arbitration_id - SDO_RESPONSE_BASE in self._busy:
            self._link.deliver(frame)
        else:
            self.dropped_responses += 1

    async def identify(self, request: Identify) -> DeviceReport:
        """Identify and configure one node, in a worker thread; its report."""
        plan = self._plans[request.node_id]
        async with self._locks[request.node_id]:
            self.in_flight += 1
            self._busy.add(request.node_id)
            try:
                report = await asyncio.to_thread(self._identify_blocking, plan)
            finally:
                self._busy.discard(request.node_id)
                self.in_flight -= 1
        report = replace(report, generation=request.generation)
        self.reports.append(report)
        return report

    async def check_errors(self, request: CheckErrors) -> ErrorsReport:
        """Read the node's errors again, in a worker thread; what was found."""
        node = self._nodes[request.node_id]
        async with self._locks[request.node_id]:
            self._busy.add(request.node_id)
            try:
                errors, problem = await asyncio.to_thread(self._errors_blocking, node)
            finally:
                self._busy.discard(request.node_id)
        return ErrorsReport(request.node_id, request.generation, errors, problem)

    # ------------------------------------------------------------ in the worker thread

    def _identify_blocking(self, plan: DevicePlan) -> DeviceReport:
        node = self._nodes[plan.node_id]
        started_s = time.perf_counter()
        values: dict[str, int] = {}
        aborts: list[ObjectAbort] = []
        expected_type = self._device_types[plan.node_id]
        failure: ObjectFailure | None = None
        unanswered: str | None = None
        try:
            for key, (index, subindex) in IDENTITY_READS:
                try:
                    values[key] = self._read(node, index, subindex)
                except SdoAbortError as exc:
                    aborts.append(ObjectAbort(index, subindex, exc.abort_code))
            errors = self._read_errors(node)
        except SdoProtocolError as exc:
            failure = ObjectFailure(exc.index, exc.subindex, str(exc), exc.abort_code)
        except CanopenEdsError as exc:  # ours, not the node's: the EDS lacks an object
            failure = ObjectFailure(None, 0, str(exc))
        except (SdoError, CanError) as exc:
            unanswered = str(exc)
        if failure is not None or unanswered is not None:
            return DeviceReport(
                plan.node_id,
                0,
                None,
                unanswered=unanswered,
                read_aborts=tuple(aborts),
                duration_s=time.perf_counter() - started_s,
                failure=failure,
                expected_device_type=expected_type,
            )
        identity = DeviceIdentity(**values)
        configured: tuple[ConfigResult, ...] = ()
        # A node that is not the one configured is left as it is.
        if assess(identity, plan.expected_serial, expected_device_type=expected_type).usable:
            configured = self._configure(node, plan.writes)
        return DeviceReport(
            plan.node_id,
            0,
            identity,
            read_aborts=tuple(aborts),
            configured=configured,
            duration_s=time.perf_counter() - started_s,
            unwritable=plan.unwritable,
            errors=errors,
            expected_device_type=expected_type,
        )

    def _read_errors(self, node: canopen.RemoteNode) -> DeviceErrors:
        """0x1001 and the newest entry of 0x1003, those the EDS describes; an abort (the
        node has none) is no fault: nothing known of it."""
        od = node.object_dictionary
        register: int | None = None
        newest: tuple[int, ...] = ()
        if od.get_variable(*ERROR_REGISTER) is not None:
            with contextlib.suppress(SdoAbortError):
                register = self._read(node, *ERROR_REGISTER)
        if od.get_variable(*NEWEST_ERROR) is not None:
            with contextlib.suppress(SdoAbortError):
                if self._read(node, *ERROR_COUNT) > 0:
                    newest = (self._read(node, *NEWEST_ERROR),)
        return DeviceErrors(register, newest)

    def _errors_blocking(self, node: canopen.RemoteNode) -> tuple[DeviceErrors | None, str]:
        try:
            return self._read_errors(node), ""
        except (SdoError, CanError) as exc:
            return None, str(exc)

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
            except SdoProtocolError as exc:
                # An answer that is not CiA 301's: nothing more is asked of this node.
                results.append(
                    ConfigResult(write, abort_code=exc.abort_code, message=f"{exc}; used as it is")
                )
                break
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
        data = self._transfer(node, SdoUpload(index, subindex), what)
        size = len(variable) // 8
        if len(data) < size:
            # The node answered, with a value of the wrong size (its side is done).
            raise SdoProtocolError(
                f"{what}: an answer of {_bytes(len(data))} does not decode as "
                f"{variable.name!r} ({_bytes(size)})",
                index=index,
                subindex=subindex,
            )
        # A node may send a wider type than the object's (CiA 301): its first bytes.
        try:
            with canopen_errors(what):
                value = variable.decode_raw(data[:size])
        except SdoProtocolError as exc:
            raise SdoProtocolError(str(exc), index=index, subindex=subindex) from exc
        if not isinstance(value, int):
            raise SdoProtocolError(
                f"{what}: {value!r} is not a number", index=index, subindex=subindex
            )
        return value

    def _write(self, node: canopen.RemoteNode, index: int, subindex: int, value: int) -> None:
        variable = _variable(node.object_dictionary, index, subindex)
        what = f"SDO write of {value} to {object_name(index, subindex)} of node {node.id:#04x}"
        with canopen_errors(what):
            data = variable.encode_raw(value)
        self._transfer(node, SdoDownload(index, subindex, data), what)

    def _transfer(
        self, node: canopen.RemoteNode, transfer: SdoUpload | SdoDownload, what: str
    ) -> bytes:
        """One bounded transfer: its requests, each answer to `transfer.take`."""
        where = {"index": transfer.index, "subindex": transfer.subindex}
        deadline_s = time.monotonic() + self.transfer_bound_s
        bound = (
            f"not done within {self.transfer_bound_s * 1000:.0f} ms "
            f"({MAX_EXCHANGES} answers of can.sdo_timeout_ms)"
        )
        request = transfer.request()
        while True:
            wait_s = min(self._timeout_s, deadline_s - time.monotonic())
            if wait_s <= 0:
                self._abort(node, transfer, ABORT_TIMED_OUT, what)
                raise SdoBoundError(f"{what}: {bound}", ABORT_TIMED_OUT, **where)
            try:
                with canopen_errors(what):
                    answer = self._exchange(node.sdo, request, wait_s)
                if answer is None:
                    raise SdoTimeoutError(f"{what}: no answer within {wait_s * 1000:.0f} ms")
            except SdoTimeoutError as exc:
                self._abort(node, transfer, ABORT_TIMED_OUT, what)
                if wait_s < self._timeout_s:  # the deadline, not the answer's own bound
                    raise SdoBoundError(f"{what}: {bound}", ABORT_TIMED_OUT, **where) from exc
                raise
            except SdoProtocolError as exc:
                raise SdoProtocolError(str(exc), **where) from exc
            step = transfer.take(answer)
            if isinstance(step, SdoNext):
                request = step.request
            elif isinstance(step, SdoValue):
                return step.data
            elif isinstance(step, SdoNodeAbort):
                code = step.abort_code
                raise SdoAbortError(f"{what} aborted: {describe_abort(code)}", code)
            else:
                assert isinstance(step, SdoFault)
                error = SdoBoundError if step.bound else SdoProtocolError
                if step.abort_code is not None:
                    self._abort(node, transfer, step.abort_code, what)
                    raise error(
                        f"{what}: {step.reason}; aborted with {describe_abort(step.abort_code)}",
                        step.abort_code,
                        **where,
                    )
                raise error(f"{what}: {step.reason}", **where)

    @staticmethod
    def _exchange(client: SdoClient, request: bytes, wait_s: float) -> bytes | None:
        """Send a request and wait for its answer (None: none came) on canopen's client:
        its subscription to the node's response id and its queue; what the answer means
        is `transfer.take`'s, and a timeout the caller's (with an abort naming the
        object, which canopen's own would not). Answers of an earlier request that came
        late are not this one's."""
        responses = client.responses
        for _ in range(responses.qsize()):
            try:
                responses.get_nowait()
            except queue.Empty:
                break
        client.network.send_message(client.rx_cobid, request)
        try:
            return bytes(responses.get(timeout=wait_s))
        except queue.Empty:
            return None

    def _abort(
        self, node: canopen.RemoteNode, transfer: SdoUpload | SdoDownload, code: int, what: str
    ) -> None:
        """Abort the transfer towards the node (CiA 301: the object named). A node that
        cannot be told keeps its side open until its own timeout: what failed is
        reported either way."""
        frame = abort_request(transfer.index, transfer.subindex, code)
        try:
            with canopen_errors(f"abort of the {what}"):
                node.sdo.network.send_message(node.sdo.rx_cobid, frame)
        except CanError:
            pass
