"""candump `-L` logs of `Frame`s, written and read by python-can's own writer and reader.

The I/O edge of the simulated rig's offline mode: `SimulatedRig.generate` makes the
frames, these put them in a file that `can.LogReader`, candump's readers and canplayer
read, and back.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import can

from drivers.can.bus import frame_from_message, message_from_frame
from drivers.can.frames import Frame


def frames_to_messages(frames: Iterable[Frame], channel: str | None = None) -> list[can.Message]:
    """Frames as `can.Message`s (what python-can's writers take)."""
    return [message_from_frame(frame, channel=channel) for frame in frames]


def write_candump_log(frames: Iterable[Frame], path: Path | str, channel: str = "vcan0") -> None:
    """A candump `-L` log written by python-can's own writer, so `can.LogReader` reads it.

    python-can appends the direction (` R`) to each line; candump's `-L` readers and
    canplayer ignore it. An error frame loses its class bits in this format.
    """
    with can.CanutilsLogWriter(str(path), channel=channel) as writer:
        for message in frames_to_messages(frames):
            writer.on_message_received(message)


def read_candump_log(path: Path | str) -> list[Frame]:
    """Every frame of a log python-can reads (candump `-L`, or any format it knows)."""
    with can.LogReader(str(path)) as reader:
        return [frame_from_message(message) for message in reader]
