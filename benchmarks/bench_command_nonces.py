"""What keeping the nonces of signed commands on disk costs each command.

    .venv/bin/python benchmarks/bench_command_nonces.py [--dir DIR] [--commands N]

`CommandGate.parse` of N signed `reload` commands, each with a new nonce: with the
nonces in memory only (`NonceCache`), and in a `NonceFile` in DIR (default: a temporary
directory; give the filesystem of `[paths] state_dir` to measure the rig's disk): one
append and one fsync per command, on the event loop. Prints the median and the maximum
per command, and the file's size at the end. Asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.mqtt.commands import CommandGate, NonceCache, sign
from drivers.mqtt.nonces import NONCE_FILE, NonceFile

KEY = b"a-bench-key-of-the-fleet-0123456789"
RIG = "zdy4500lk-01"


def run(store: NonceCache, n: int) -> list[float]:
    gate = CommandGate(allow_commissioning=True, key=KEY, rig_id=RIG, nonces=store)
    start = dt.datetime.now(dt.UTC)
    times: list[float] = []
    for i in range(n):
        now = start + dt.timedelta(milliseconds=20 * i)
        raw = json.dumps(sign("reload", {"id": i}, KEY, rig=RIG, now=now, nonce=f"n{i}"))
        begin = time.perf_counter()
        gate.parse("reload", raw.encode(), now=now)
        times.append(time.perf_counter() - begin)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dir", type=Path, default=None)
    parser.add_argument("--commands", type=int, default=2000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp_name:
        path = Path(tmp_name) / NONCE_FILE
        cases: list[tuple[str, NonceCache]] = [
            ("in memory", NonceCache()),
            (f"file in {Path(tmp_name).parent}", NonceFile.load(path, time.time())),
        ]
        for name, store in cases:
            ms = [t * 1e3 for t in run(store, args.commands)]
            print(
                f"{name}: {args.commands} signed commands, median {statistics.median(ms):.3f} ms, "
                f"max {max(ms):.3f} ms per command"
            )
        print(f"file at the end: {path.stat().st_size} bytes")


if __name__ == "__main__":
    main()
