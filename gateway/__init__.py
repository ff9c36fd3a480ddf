"""The rodfeed service and its command line.

Rooms, one per program (each package's docstring says what is in it):

* `service/` — the daemon, `rodfeed run`;
* `telemetry/` — what the daemon publishes: MQTT, discovery, metrics, logs;
* `cli/` — the `rodfeed` command line;
* `offline/` — pose, calibrate, predict, sign-model, replay;
* `commissioning/` — plan, evaluate, report, and `rodfeed commission`'s guide;
* `demo/` — the worked example, the live demo, the simulated rig's process;
* `dashboard/` — `rodfeed dashboard`, the operators' web page (a process of its own);
* `shared/` — what the daemon and the offline tools both use: files, poses, models, fits.

Error tree (everything the service raises derives from `GatewayError`; the command
line's bad input is `shared.inputs.BadInputError`, a `compensation.InputError`)::

    GatewayError
    ├── GatewayFault        the CAN link failed: `rodfeed run` exits 1, systemd restarts it
    └── CommandError        a command that cannot be carried out now: answered with the
                            error, nothing changed

Driver errors (`drivers.can.CanError`, `drivers.efort.RobotError`,
`drivers.mqtt.MqttLinkError`) are answers, events and states here, never exceptions out
of the service; `gateway.cli.main` turns what reaches it into an exit status and one line.
"""

import os

# One BLAS/OpenMP thread for the command line and the daemon: on the rig's two cores the
# fits' small matrices gain nothing from threads, and threads that spin beside other work
# oversubscribe the cores (fit --method auto 6x slower under load). Set here,
# as `rodfeed` (gateway.cli.main) imports this package before numpy loads; threadpoolctl is
# not installed. An operator's own setting wins.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

# The release (pyproject reads it from here); `rodfeed --version`, `state`, model files.
__version__ = "0.2.0.dev0"
