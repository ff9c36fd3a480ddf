"""CANopen device management against nodes that do not behave: how long one node's
identification takes when its answers hit the bounds, and how many NMT starts go out.

    .venv/bin/python benchmarks/bench_canopen_bounds.py [--seconds S]

1. Identification time (the report's `duration_s`, what `startup_ms` says) of the lift
   node with the gateway's `CanopenMaster` at the shipped `sdo_timeout_ms` (500 ms),
   against a node scripted in this process (tests/support/sdo_responder.py, no bus): a right
   encoder; every value 1 byte; an endless segmented upload (7 bytes a segment, never
   the last); the same answered 400 ms late each; no answer at all.
2. NMT starts in S seconds (default 60) of the gateway's reducer, on its own poll period
   and a virtual clock: the lift node on the bus and pre-operational (it refuses the
   start: its heartbeat says pre-operational every 200 ms), translation and angle
   configured and never on the bus. Counted per node id, node 0 (all) included.

Prints the figures; asserts nothing. Part 2 uses only what the reducer had before the
bounds, so the same script gives the figures of an older checkout.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from config import RodfeedConfig, load_config
from drivers.can.canopen_frames import NmtState, encode_heartbeat
from drivers.can.devices import DeviceIdentity, DeviceReport, Identify
from drivers.can.reducer import CanReducer, Send

LIFT, TRANSLATION, ANGLE = 0x11, 0x12, 0x13


def identification_times(config: RodfeedConfig) -> None:
    from tests.support.hostile_node import command, expedited, multiplexer  # noqa: PLC0415
    from tests.support.sdo_responder import encoder_answer, scripted_master  # noqa: PLC0415

    def endless(request: bytes) -> Sequence[bytes]:
        if command(request) == 0x40:
            return [bytes((0x40,)) + request[1:4] + bytes(4)]
        if command(request) == 0x60:
            return [bytes((request[0] & 0x10,)) + bytes(range(1, 8))]
        return []

    def late(answer: Callable[[bytes], Sequence[bytes]]) -> Callable[[bytes], Sequence[bytes]]:
        def slow(request: bytes) -> Sequence[bytes]:
            time.sleep(0.4)  # on the loop, as a node that answers late
            return answer(request)

        return slow

    def one_byte(request: bytes) -> Sequence[bytes]:
        if command(request) == 0x40:
            return [expedited(*multiplexer(request), b"\x01")]
        return encoder_answer(request)

    nodes: dict[str, Callable[[bytes], Sequence[bytes]]] = {
        "a right encoder": encoder_answer,
        "every value 1 byte": one_byte,
        "endless segmented upload": endless,
        "endless, each answer 400 ms late": late(endless),
        "no answer": lambda request: [],
    }
    print(f"identification of one node, sdo_timeout_ms {config.can.sdo_timeout_ms:g}:")
    for name, answer in nodes.items():

        async def one(
            name: str = name, answer: Callable[[bytes], Sequence[bytes]] = answer
        ) -> None:
            async with scripted_master(
                config,
                lambda node, request: answer(request) if command(request) != 0x80 else [],
                sdo_timeout_ms=config.can.sdo_timeout_ms,
            ) as (master, port):
                report = await master.identify(Identify(LIFT, 1, "bench"))
            outcome = (
                "identified"
                if report.identity is not None
                else "failure"
                if report.failure is not None
                else "no answer"
            )
            aborts = sum(1 for _, data in port.requests if data[0] & 0xE0 == 0x80)
            print(
                f"  {name:34s} {report.duration_s * 1000:8.1f} ms  {outcome:10s} "
                f"{len(port.requests):3d} requests ({aborts} aborts)"
            )

        asyncio.run(one())


def nmt_starts(config: RodfeedConfig, seconds: float) -> None:
    period_s = config.service.nmt_poll_period_ms / 1000.0
    reducer = CanReducer(
        config.can, config.sensors, nmt_poll_period_s=period_s, device_management=True
    )
    identity = DeviceIdentity(0x0008_0196, 0, 0x406, 0x10000, 1001)
    sent: Counter[int] = Counter()
    pending: list[tuple[float, Identify]] = []

    def act(outputs: list[object], now_s: float) -> None:
        for output in outputs:
            if isinstance(output, Send):
                sent[output.frame.data[1]] += 1
            elif isinstance(output, Identify):
                pending.append((now_s, output))

    act(list(reducer.start(0.0)), 0.0)
    step_s, now_s = 0.01, 0.0
    while now_s < seconds:
        now_s = round(now_s + step_s, 6)
        for asked_s, request in list(pending):
            node = request.node_id
            # The lift answers at once; the others' transfers time out.
            due_s = asked_s + (0.01 if node == LIFT else config.can.sdo_timeout_ms / 1000.0)
            if now_s >= due_s:
                pending.remove((asked_s, request))
                report = DeviceReport(
                    node,
                    request.generation,
                    identity if node == LIFT else None,
                    unanswered=None if node == LIFT else "no answer",
                )
                act(list(reducer.identified(report, now_s)), now_s)
        if round(now_s * 1000) % 200 == 0:
            act(list(reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), now_s)), now_s)
        act(list(reducer.tick(now_s)), now_s)
    print(f"NMT starts in {seconds:g} s (the lift pre-operational, 0x12 and 0x13 not on the bus):")
    for node in (0, LIFT, TRANSLATION, ANGLE):
        print(f"  node {node:#04x}: {sent[node]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    config = load_config(environ={})
    try:
        identification_times(config)
    except ImportError as exc:  # an older checkout: no bounded master to time
        print(f"identification times: not measured here ({exc})")
    nmt_starts(config, args.seconds)


if __name__ == "__main__":
    main()
