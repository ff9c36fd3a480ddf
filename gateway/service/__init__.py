"""The daemon, `rodfeed run`: what runs on the rig PC for months.

`root` is the composition root (builds every part from the configuration, owns one
TaskGroup of named tasks); `feed` decides a feed (pure: sensors in, a target or a refusal
out); `cycle` carries it out (queue, abort latch, handshake with the robot); `commands`
answers teach, zero, refit, reload; `knowledge` holds the model and the zero points in
use; `store` and `taught` keep the state directory's files durably; `state` and
`bounded` say the gateway's state and why, within a size; `can_side`, `links` and
`device_events` are its CAN side, its links and the events of device management;
`refit` runs a fit in a child process.

Nothing here imports `gateway.offline`, `gateway.commissioning` or `gateway.demo`
(an import-linter contract).
"""
