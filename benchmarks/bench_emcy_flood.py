"""Feed latency and the events kept while an encoder floods the bus with EMCYs.

    .venv/bin/python benchmarks/bench_emcy_flood.py [--rates 0,2000,5000] [--feeds N]
        [--gap-ms G]

The gateway on a `virtual` bus with the simulated rig and the fake robot on loopback
(as benchmarks/bench_gateway.py), its MQTT link pointed at a port where no broker
listens (the broker is away: every event waits in the link's buffer). The lift's node
sends EMCY "error reset" frames at each rate, the worst flood that still lets feeds be
served (an EMCY with an error code refuses them, by design); rate 0 is the same run
without a flood. During it, N feeds one after another, G ms apart; for each:

* end to end: from the request frame put on the bus to the mailbox write (what the PLC
  waits for, and where a CAN task that lags behind shows);
* the gateway's own figure, from the frame taken off the bus to the write
  (`rodfeed_feed_latency_seconds`);
* feeds not answered within 10 s, and the final answer of the others;
* the event loop's lag (how late a 10 ms sleep wakes).

Then the events: how many feed events (requested, sent, accepted, placed, refused)
the gateway published, how many are still held for the broker, how many of all events
the buffer dropped. Prints figures; asserts nothing. Runs against any tree that has
`tests/support/gateway_harness.py` (copy it into a baseline checkout for the before figure).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation.teaching import format_teaching_csv
from config.links import MqttConfig
from drivers.can.canopen_frames import encode_emcy
from drivers.can.plc_frames import PlcCommand
from drivers.mqtt import MqttLink
from gateway.shared import fitting
from tests.support.broker import free_port
from tests.support.gateway_harness import System, finished, running_system
from tests.support.rig import make_teaching, rigid_error, shipped_rig

LIFT = 0x11
FEED_KINDS = {"requested", "sent", "accepted", "placed", "refused"}


def held_events(link: MqttLink) -> list[dict[str, Any]]:
    """The events the link holds for the broker, whichever outbox this tree has."""
    outbox: Any = link._outbox
    messages = outbox.events() if hasattr(outbox, "events") else list(outbox._events)
    return [json.loads(m.payload) for m in messages]


async def flood(system: System, per_s: float, stop: asyncio.Event, sent: list[int]) -> None:
    """EMCY resets of the lift at `per_s`, in batches every 5 ms, until `stop`."""
    layout = system.gateway.reducer.layout
    frame = encode_emcy(LIFT, 0, layout=layout)
    loop = asyncio.get_running_loop()
    start = loop.time()
    while not stop.is_set():
        due = int((loop.time() - start) * per_s) - sent[0]
        for _ in range(max(0, due)):
            await system.rig_port.send(frame)
        sent[0] += max(0, due)
        await asyncio.sleep(0.005)


async def lag_watch(stop: asyncio.Event, lags_ms: list[float]) -> None:
    """How late a 10 ms sleep of the event loop wakes: the loop's lag."""
    loop = asyncio.get_running_loop()
    while not stop.is_set():
        before = loop.time()
        await asyncio.sleep(0.01)
        lags_ms.append((loop.time() - before - 0.01) * 1e3)


async def measure(tmp: Path, model: Path, per_s: float, feeds: int, gap_s: float) -> dict[str, Any]:
    link = MqttLink(
        MqttConfig(enabled=True, host="127.0.0.1", port=free_port()),
        "bench",
        backoff_initial_s=0.5,
        backoff_max_s=1.0,
    )
    async with running_system(tmp, model=model, mqtt=link) as system:
        gateway = system.gateway
        # The mailbox polled as in benchmarks/bench_gateway.py, so the figures compare.
        robot = gateway.config.robot.model_copy(update={"poll_period_ms": 1.0})
        gateway.config = gateway.config.model_copy(update={"robot": robot})
        stop, sent = asyncio.Event(), [0]
        started = time.monotonic()
        flooding = asyncio.create_task(flood(system, per_s, stop, sent))
        lags_ms: list[float] = []
        watching = asyncio.create_task(lag_watch(stop, lags_ms))
        await asyncio.sleep(1.0)
        end_to_end_ms: list[float] = []
        own_ms: list[float] = []
        unanswered = 0
        outcomes: Counter[str] = Counter()
        for i in range(feeds):
            await asyncio.sleep(gap_s)
            seq = (i + 1) % 256
            system.forget(seq)
            sent_s = time.monotonic()
            await system.request(PlcCommand.FEED, rod=i, sequence=seq)
            try:
                answers = await system.wait_answer(seq, finished, timeout_s=10.0)
            except AssertionError:
                unanswered += 1
                continue
            outcomes[f"{answers[-1]:#04x}"] += 1
            record = next(
                (r for r in reversed(gateway.history) if r.request.plc_sequence == seq), None
            )
            if record is None or record.written_s is None:
                continue
            end_to_end_ms.append((record.written_s - sent_s) * 1e3)
            own_ms.append((record.written_s - record.request.received_s) * 1e3)
        stop.set()
        await flooding
        await watching
        seconds = time.monotonic() - started
        published = [k for k, _ in system.events]
        held = held_events(link)
        return {
            "rate": per_s,
            "achieved": sent[0] / seconds,
            "end_to_end_ms": end_to_end_ms,
            "own_ms": own_ms,
            "unanswered": unanswered,
            "outcomes": dict(sorted(outcomes.items())),
            "feeds": feeds,
            "events": len(published),
            "feed_events": sum(k in FEED_KINDS for k in published),
            "feed_events_held": sum(e.get("event") in FEED_KINDS for e in held),
            "dropped": link.events_dropped,
            "emcy_frames": gateway.reducer.frames["emcy"],
            "lag_ms": lags_ms,
        }


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[int(0.99 * (len(ordered) - 1))] if ordered else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rates", default="0,2000,5000")
    parser.add_argument("--feeds", type=int, default=40)
    parser.add_argument("--gap-ms", type=float, default=100.0)
    args = parser.parse_args()
    config, chain, grid = shipped_rig()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        teach = tmp / "teach.csv"
        teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
        model = tmp / "model.json"
        fitting.fit(config, teach, model, "paper")
        for rate in (float(r) for r in args.rates.split(",")):
            run_dir = tmp / f"rate-{rate:.0f}"
            run_dir.mkdir()
            with contextlib.suppress(KeyboardInterrupt):
                got = asyncio.run(measure(run_dir, model, rate, args.feeds, args.gap_ms / 1e3))
            e2e, own, lag = got["end_to_end_ms"], got["own_ms"], got["lag_ms"]
            print(
                f"EMCY flood {rate:.0f}/s (achieved {got['achieved']:.0f}/s, "
                f"{got['emcy_frames']} taken in): {len(e2e)} of {got['feeds']} feeds written, "
                f"{got['unanswered']} unanswered in 10 s; final answers {got['outcomes']}"
            )
            print(
                f"  event loop lag: median {statistics.median(lag):.1f} ms, p99 {p99(lag):.1f} ms, "
                f"max {max(lag):.0f} ms"
            )
            if e2e:
                print(
                    f"  request frame on the bus -> mailbox write: median "
                    f"{statistics.median(e2e):.2f} ms, p99 {p99(e2e):.2f} ms, "
                    f"max {max(e2e):.2f} ms"
                )
                print(
                    f"  frame taken in -> mailbox write (rodfeed_feed_latency_seconds): "
                    f"median {statistics.median(own):.2f} ms, p99 {p99(own):.2f} ms"
                )
            print(
                f"  broker away: {got['events']} events published, {got['dropped']} dropped; "
                f"feed events {got['feed_events']} published, {got['feed_events_held']} "
                f"still held, {got['feed_events'] - got['feed_events_held']} lost"
            )


if __name__ == "__main__":
    main()
