"""A Sparkplug edge node in a process of its own, for the test that kills it (SIGKILL:
nothing of it runs after, so only the broker can say it died):

    python -m tests.support.sparkplug_edge HOST PORT NODE

It connects, births, prints ``born <bdSeq>`` once, and then runs until it is killed.
"""

from __future__ import annotations

import asyncio
import sys

from config.links import SparkplugConfig
from drivers.sparkplug.edge import SparkplugEdge
from drivers.sparkplug.payloads import Datatype, MetricSpec


async def main(host: str, port: int, node: str) -> None:
    config = SparkplugConfig(enabled=True, host=host, port=port, edge_node_id=node)
    metrics = [MetricSpec("sensors/lift/value", Datatype.DOUBLE, unit="mm")]
    async with SparkplugEdge(
        config, node, metrics, backoff_initial_s=0.05, backoff_max_s=0.2
    ) as edge:
        edge.update({"sensors/lift/value": 1.0})
        while not edge.born:
            await asyncio.sleep(0.01)
        print(f"born {edge.bdseq}", flush=True)
        await asyncio.Event().wait()


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], int(sys.argv[2]), sys.argv[3]))
