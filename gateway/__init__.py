"""The rodfeed service and its command line.

Rooms:

* `cli`, `cli_parser` — the `rodfeed` command line (interfaces §2): the commands, and
  their grammar with the argument types that refuse bad input before anything runs;
* `offline` — pose, calibrate, fit, predict: file I/O around the core;
* `replay` — a CAN log through the live path (the CAN reducer and the planner);
* `commissioning`, `operator` — plan, simulate, evaluate; `rodfeed command`;
* `service` — the daemon's composition root: builds every part from the configuration,
  owns one TaskGroup of named tasks;
* `feed` — the decision of a feed (pure): sensors in, a target or a refusal out;
* `cycle` — the feed cycle: queue, abort, handshake with the robot;
* `commands` — teach, zero, refit, reload and the MQTT command dispatch;
* `state` — the gateway's state and why, and the `state` document (pure);
* `publish` — events, retained topics, sensors, systemd's STATUS=;
* `knowledge` — the compensation model and the zero points in use;
* `store` — the state directory's files (calibration, teaching, health), durably;
* `demo`, `live_demo` — `rodfeed demo --worked-example` and `rodfeed demo`;
* `can_side`, `links`, `device_events` — the daemon's CAN side (frames, NMT, the CANopen
  master's reports), its links to the world, the events of device management;
* `logs`, `metrics` — start-up lines and journald-aware logging; the `/metrics` series;
* `sim_rig` — `rodfeed sim-rig`, the simulated rig as a process of its own;
* `discovery`, `payloads` — Home Assistant discovery; what is published, rounded;
* `guide`, `taught`, `commission`, `commission_tui` — the commissioning guide (pure core,
  the teaching file's labels, the session, the terminal) of `rodfeed commission`;
* `dashboard` — `rodfeed dashboard`, the operators' web page (a process of its own);
* `report`, `progress`, `terminal` — `evaluate --report`'s page; progress bars; tables;
* `refit` — a refit in a child process, off the daemon's event loop and GIL.

Error tree (everything the service raises derives from `GatewayError`; the command
line's bad input is `offline.BadInputError`, a `compensation.InputError`)::

    GatewayError
    ├── GatewayFault        the CAN link failed: `rodfeed run` exits 1, systemd restarts it
    └── CommandError        a command that cannot be carried out now: answered with the
                            error, nothing changed

Driver errors (`drivers.can.CanError`, `drivers.efort.RobotError`,
`drivers.mqtt.MqttLinkError`) are answers, events and states here, never exceptions out
of the service; `gateway.cli` turns what reaches it into an exit status and one line.
"""

import os

# One BLAS/OpenMP thread for the command line and the daemon: on the rig's two cores the
# fits' small matrices gain nothing from threads, and threads that spin beside other work
# oversubscribe the cores (fit --method auto 6x slower under load, issue 12). Set here,
# as `rodfeed` (gateway.cli) imports this package before numpy loads; threadpoolctl is
# not installed. An operator's own setting wins.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

# The release (pyproject reads it from here); `rodfeed --version`, `state`, model files.
__version__ = "0.2.0.dev0"
