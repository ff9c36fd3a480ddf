"""A flood of boot-up heartbeats is not answered frame for frame: at most one NMT start
(or, with device management, one identification) per node and `nmt_retry_s`; the last
boot-up is answered once that time is up (a device swapped back within it is still
identified), and a reboot a while later is answered at once again."""

from __future__ import annotations

import pytest

from config import RodfeedConfig
from drivers.can.canopen_frames import NmtState, encode_heartbeat
from drivers.can.devices import Identify
from drivers.can.reducer import CanReducer, Send

ANGLE = 0x13


@pytest.mark.parametrize("device_management", [False, True])
def test_a_boot_up_flood_is_answered_once_a_second(
    config: RodfeedConfig, device_management: bool
) -> None:
    reducer = CanReducer(config.can, config.sensors, device_management=device_management)
    reducer.start(0.0)
    boot = encode_heartbeat(ANGLE, NmtState.BOOT_UP)
    answers = []
    for k in range(5000):  # 1700 a second for 3 s
        now_s = 10.0 + k * 0.0006
        answers += [o for o in reducer.step(boot, now_s) if _answers_boot_up(o)]
    assert 1 <= len(answers) <= 4, len(answers)
    # The last of the flood, once nmt_retry_s is up: answered, exactly once.
    quiet = [o for k in range(1, 10) for o in reducer.tick(now_s + k * 0.5) if _answers_boot_up(o)]
    assert len(quiet) == 1
    assert reducer.frames["heartbeat"] == 5000
    # A reboot later on is a reboot: answered at once.
    later = [o for o in reducer.step(boot, 30.0) if _answers_boot_up(o)]
    assert len(later) == 1


def _answers_boot_up(output: object) -> bool:
    """An NMT start or an identification of the angle's node for its boot-up (the
    silent-node poll starts nodes too, once per nmt_retry_s: not what is counted)."""
    if isinstance(output, Send):
        return output.why == "boot-up" and output.frame.data == bytes([0x01, ANGLE])
    return isinstance(output, Identify) and output.node_id == ANGLE and output.reason == "boot-up"
