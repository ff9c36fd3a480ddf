"""Replay throughput: a candump log of ≥ 100 000 frames through the decoder, and the
same log through a bare python-can read loop, in one run.

    .venv/bin/python benchmarks/bench_replay.py [--frames N] [--model]

Prints frames/s of both and their ratio; asserts nothing. Aim: at least 3x the
worst-case frame rate of a 1 Mbit/s bus (about 7 400 frames/s, so 22 200)
and at least half the bare read rate.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation import paper, paper_scalar
from config import load_config
from drivers.can.canopen_frames import NmtState, encode_heartbeat, encode_nmt_start, encode_tpdo
from drivers.can.plc_frames import PlcCommand, encode_plc_request
from gateway.offline.replay import log_frames, replay
from tests.support.rig import make_teaching, rigid_error, shipped_rig

MAX_FRAME_RATE_1MBIT = 7_400


def write_log(path: Path, frames: int, seed: int = 0) -> int:
    """Three encoders at 20 ms, heartbeats at 1 s, a feed request every 2 s."""
    config = load_config(environ={})
    sensors = config.sensors
    nodes = [(sensors.lift, 200.0), (sensors.translation, 100.0), (sensors.angle, 15.0)]
    rng = np.random.default_rng(seed)
    written = 0
    t0 = 1_700_000_000.0
    with can.Logger(str(path)) as log:

        def put(frame, t_s: float) -> None:  # type: ignore[no-untyped-def]
            nonlocal written
            log(
                can.Message(
                    timestamp=t_s,
                    arbitration_id=frame.arbitration_id,
                    data=frame.data,
                    is_extended_id=False,
                )
            )
            written += 1

        for sensor, _ in nodes:
            put(encode_heartbeat(sensor.node_id, NmtState.BOOT_UP), t0)
            put(encode_nmt_start(sensor.node_id), t0 + 0.001)
        cycle, sequence = 0, 0
        while written < frames:
            t = t0 + 0.05 + cycle * 0.020
            for sensor, value in nodes:
                wobble = value + rng.normal(0.0, 0.05)
                count = round((wobble - sensor.zero_value) / sensor.coefficient + sensor.zero_count)
                put(encode_tpdo(sensor.node_id, count), t + rng.uniform(0, 0.002))
            if cycle % 50 == 0:
                for sensor, _ in nodes:
                    put(encode_heartbeat(sensor.node_id, NmtState.OPERATIONAL), t + 0.003)
            if cycle % 100 == 99:
                sequence = (sequence + 1) % 256
                put(encode_plc_request(PlcCommand.FEED, sequence, cycle // 100), t + 0.004)
            cycle += 1
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=120_000)
    parser.add_argument(
        "--model",
        action="store_true",
        help="compensate each request with a paper model (default: theoretical)",
    )
    args = parser.parse_args()
    config, chain, grid = shipped_rig()
    predictor = None
    if args.model:
        model = paper.fit(make_teaching(chain, grid, rigid_error()), chain, grid)
        predictor = paper_scalar.PaperPredictor.build(model, chain, config.working_range)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.log"
        total = write_log(path, args.frames)

        start = time.perf_counter()
        bare = sum(1 for _ in can.LogReader(str(path)))
        bare_s = time.perf_counter() - start

        start = time.perf_counter()
        lines = list(replay(config, log_frames(path), predictor))
        replay_s = time.perf_counter() - start

    assert bare == total
    bare_rate, replay_rate = bare / bare_s, total / replay_s
    print(
        f"log: {total} frames, {len(lines)} feed requests "
        f"({'paper model' if predictor else 'theoretical targets'})"
    )
    print(f"bare python-can LogReader loop: {bare_rate:10.0f} frames/s")
    print(f"rodfeed replay (decode, track, judge): {replay_rate:10.0f} frames/s")
    print(f"replay / bare:                  {replay_rate / bare_rate:10.2f}")
    print(f"replay / worst-case 1 Mbit/s:   {replay_rate / MAX_FRAME_RATE_1MBIT:10.1f} x")


if __name__ == "__main__":
    main()
