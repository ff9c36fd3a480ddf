"""The `rodfeed` command line (interfaces §2).

Machine output is JSON on stdout, one object per line. Bad input exits with
status 2 and one line on stderr naming what and where; runtime failures (a
link that cannot be reached, a file that cannot be written) exit with 1.
No traceback reaches the user.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import os
import re
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any, NoReturn

import numpy as np

from compensation.errors import CompensationError, InputError
from compensation.finite_json import dumps
from config import ConfigError, RodfeedConfig
from config.loader import load_layers
from drivers.files import FileStoreError
from gateway.cli import parser as cli_parser
from gateway.cli.parser import FAULT_FLAGS, Command, Parser, UsageError

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_BAD_INPUT = 2

log = logging.getLogger("rodfeed.gateway")

# What ends a line for a reader of stderr (str.splitlines): written escaped, so that an
# error stays one line when it quotes a file name, an argument or a file's content.
_ONE_LINE = str.maketrans({c: repr(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"})


def _fail(message: object) -> None:
    """The one line on stderr of a command that failed."""
    print(str(message).translate(_ONE_LINE), file=sys.stderr)


# A lone surrogate: a file name that is not UTF-8, as Python decodes it from argv.
_SURROGATE = re.compile("[\ud800-\udfff]")


def _emit(obj: dict[str, Any]) -> None:
    # NaN and infinity become null (compensation.finite_json): an answer never dies on
    # a number, and no reader gets a token JSON does not have.
    text = dumps(obj, ensure_ascii=False)
    # UTF-8 cannot carry a lone surrogate: it goes out as its JSON escape, which a
    # reader decodes back to the same string.
    sys.stdout.write(_SURROGATE.sub(lambda m: f"\\u{ord(m.group()):04x}", text) + "\n")


def _cmd_pose(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.offline import geometry  # noqa: PLC0415

    _emit(geometry.pose(config, args.height, args.translation, args.angle))
    return EXIT_OK


def _cmd_calibrate(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.offline import calibration  # noqa: PLC0415

    _emit(
        calibration.calibrate(
            config,
            args.counts[0],
            args.counts[1],
            args.span,
            sensor=args.sensor,
            readings=args.read or (),
        )
    )
    return EXIT_OK


def _cmd_fit(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.cli.progress import bar  # noqa: PLC0415 - rich, only for a terminal
    from gateway.shared import fitting, keys  # noqa: PLC0415

    method = args.method or config.compensation.default_method
    if args.line_fit is not None:
        if method != "paper":
            raise UsageError(f"rodfeed fit: --line-fit is the paper method's, not {method}'s")
        compensation = config.compensation.model_copy(update={"line_fit": args.line_fit})
        config = config.model_copy(update={"compensation": compensation})
    # The key first: a fit of minutes is not lost to a key that cannot sign.
    key = None if args.sign_key is None else keys.read_signing_key(args.sign_key)
    with bar(f"fit {method}") as progress:
        fitted = fitting.fit(
            config,
            args.teaching,
            args.out,
            method,
            progress=progress,
            allow_far=args.allow_far,
            signing_key=key,
        )
    _emit(fitted)
    return EXIT_OK


def _cmd_sign_model(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.offline import signing  # noqa: PLC0415
    from gateway.shared import keys  # noqa: PLC0415

    _emit(signing.sign_model(args.model, keys.read_signing_key(args.key)))
    return EXIT_OK


def _cmd_predict(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.offline import prediction  # noqa: PLC0415
    from gateway.shared import models  # noqa: PLC0415

    single = args.input is None
    if single and None in (args.height, args.translation, args.angle):
        raise UsageError("rodfeed predict: give --height, --translation and --angle, or --input")
    if not single and any(v is not None for v in (args.height, args.translation, args.angle)):
        raise UsageError("rodfeed predict: --input excludes --height/--translation/--angle")
    params = prediction.weights_with_eta(config, args.eta)
    predictor = models.load_predictor(config, args.model)
    if single:
        queries = [[args.height, args.translation, args.angle]]
    else:
        queries = prediction.read_queries(args.input).tolist()
    for answer in prediction.predict(config, predictor, np.array(queries, dtype=float), params):
        if single and answer.reason:
            raise InputError(f"{answer.message} (reason 0x{answer.reason:02x})")
        _emit(answer.line)
    return EXIT_OK


def _cmd_plan(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.cli.progress import bar  # noqa: PLC0415
    from gateway.commissioning import plan as commissioning  # noqa: PLC0415

    with bar("plan") as progress:
        sensors = commissioning.plan(
            config, args.budget, args.seed, args.grid, args.random, progress=progress
        )
    text = commissioning.write_plan(sensors, args.out)
    if text is not None:
        sys.stdout.write(text)
    else:
        _emit({"plan": str(args.out), "poses": len(sensors), "seed": args.seed, "grid": args.grid})
    return EXIT_OK


def _cmd_simulate(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from compensation.teaching import format_teaching_csv  # noqa: PLC0415
    from drivers.files import write_atomic  # noqa: PLC0415
    from gateway.cli.progress import bar  # noqa: PLC0415
    from gateway.commissioning import plan as commissioning  # noqa: PLC0415

    with bar("simulate") as progress:
        step = progress(2)
        step("the simulated rig at each position")
        teaching = commissioning.simulate(
            config, args.queries, seed=args.seed, structure=args.structure, exact=args.exact
        )
        step(f"writing {args.out}")
        write_atomic(args.out, format_teaching_csv(teaching))
    _emit(
        {
            "teaching": str(args.out),
            "poses": len(teaching),
            "seed": args.seed,
            "structure": args.structure,
            "noise": not args.exact,
        }
    )
    return EXIT_OK


def _cmd_evaluate(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.commissioning import plan as commissioning  # noqa: PLC0415

    names = args.method or list(commissioning.DEFAULT_METHODS)
    from gateway.cli.progress import bar  # noqa: PLC0415

    with bar("evaluate") as progress:
        lines, data = commissioning.evaluate(
            config, args.teaching, args.heldout, names, progress=progress
        )
    for line in lines:
        _emit(line)
    if args.report is not None:
        from gateway.commissioning.report import write_report  # noqa: PLC0415 - matplotlib, only here

        path = write_report(config, args.report, lines, data, (args.teaching, args.heldout))
        print(f"rodfeed evaluate: report written to {path}", file=sys.stderr)
    return EXIT_OK


def _cmd_methods(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.shared import fitting  # noqa: PLC0415

    for name, summary in fitting.METHODS.items():
        _emit(
            {
                "method": name,
                "summary": summary,
                "default": name == config.compensation.default_method,
            }
        )
    return EXIT_OK


def _cmd_values(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.shared import rig_values  # noqa: PLC0415

    values, commands = rig_values.rig_values(config), rig_values.rig_commands()
    if args.markdown:
        print(rig_values.markdown(values, commands), end="")
        return EXIT_OK
    for value in values:
        _emit(rig_values.entry_json(value))
    for command in commands:
        _emit(rig_values.command_json(command))
    return EXIT_OK


def _cmd_command(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.cli.command import run_command  # noqa: PLC0415 - paho only for this command

    status, result = run_command(config, args)
    _emit(result)
    return status


def _cmd_commission(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.commissioning.guide import Tolerance  # noqa: PLC0415
    from gateway.commissioning.session import GuideOptions  # noqa: PLC0415 - MQTT only for this command
    from gateway.commissioning.tui import run_commission  # noqa: PLC0415

    tolerance = Tolerance(args.tolerance_mm, args.tolerance_mm, args.tolerance_deg)
    options = GuideOptions(
        args.plan, args.auto, tolerance, args.keep_back_every, key_file=args.key_file
    )
    status, error = run_commission(config, options)
    if error is not None:
        _fail(error)
    return status


def _cmd_dashboard(config: RodfeedConfig, args: argparse.Namespace) -> int:
    # aiohttp and the broker's client load only for the page.
    from drivers.passwords import hash_password  # noqa: PLC0415
    from gateway.dashboard import app  # noqa: PLC0415

    if args.hash_password:
        try:
            password = app.read_password()
        except app.PasswordInputError as exc:
            _fail(f"rodfeed dashboard: {exc}")
            return EXIT_BAD_INPUT
        print(hash_password(password))
        return EXIT_OK
    from drivers.mqtt.errors import MqttConfigError  # noqa: PLC0415
    from gateway.telemetry.logs import setup_logging  # noqa: PLC0415

    setup_logging("info", "")
    host = args.host or config.dashboard.host
    port = config.dashboard.port if args.port is None else args.port
    try:
        app.serve(config, host, port)
    except (MqttConfigError, app.DashboardTlsError) as exc:
        _fail(f"rodfeed dashboard: {exc}")
        return EXIT_BAD_INPUT
    except OSError as exc:
        _fail(f"rodfeed dashboard: cannot serve on {host}:{port}: {exc.strerror or exc}")
        return EXIT_RUNTIME
    return EXIT_OK


def _cmd_replay(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.offline import replay  # noqa: PLC0415

    predictor = replay.load_predictor(config, args.model)
    stats = replay.ReplayStats()
    for line in replay.replay(config, replay.log_frames(args.log), predictor, stats):
        _emit(line)
    # Always counted on stderr (skipped frames are a finding, not a detail); on stdout
    # as the last line only when asked, so that every other line stays one request.
    sys.stderr.write(f"rodfeed replay: {stats.line()}\n")
    if args.summary:
        _emit({"summary": stats.as_json()})
    return EXIT_OK


def _cmd_run(config: RodfeedConfig, args: argparse.Namespace) -> int:
    # The service's modules (asyncio drivers, MQTT) load only for the daemon.
    from gateway.service.root import Gateway, GatewayFault, Links  # noqa: PLC0415
    from gateway.telemetry.logs import setup_logging, startup_lines  # noqa: PLC0415

    try:
        setup_logging(args.log_level, config.paths.log_dir)
    except OSError as exc:
        _fail(f"rodfeed run: paths.log_dir: {exc}")
        return EXIT_BAD_INPUT
    for line in startup_lines(args.layers):
        log.info("%s", line)

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop.set)
        await Gateway(config, Links.from_config(config)).run(stop)

    from drivers.can import CanError  # noqa: PLC0415
    from drivers.mqtt.link import CommandKeyError  # noqa: PLC0415
    from drivers.opcua import OpcUaConfigError  # noqa: PLC0415

    try:
        asyncio.run(serve())
    except (CommandKeyError, OpcUaConfigError) as exc:
        # A configuration error: systemd must not restart it (RestartPreventExitStatus=2).
        _fail(f"rodfeed run: {exc}")
        return EXIT_BAD_INPUT
    except (GatewayFault, CanError, OSError) as exc:
        _fail(f"rodfeed run: {exc}")
        return EXIT_RUNTIME
    return EXIT_OK


def _cmd_health(config: RodfeedConfig, args: argparse.Namespace) -> int:
    """Exit 0 when a running gateway rewrote its health file recently and is not faulted."""
    from gateway.service.store import UNHEALTHY_STATES, StateStore, read_health  # noqa: PLC0415

    path = StateStore(config.paths.state_dir).health_path
    try:
        health = read_health(path)
    except ValueError as exc:
        _emit({"healthy": False, "reason": str(exc)})
        return EXIT_RUNTIME
    age_s = time.time() - float(health["time"])
    if not math.isfinite(age_s):
        _emit({"healthy": False, "reason": f"{path}: time {health['time']!r} is not a time"})
        return EXIT_RUNTIME
    healthy = age_s <= args.max_age and health.get("state") not in UNHEALTHY_STATES
    _emit({"healthy": healthy, "state": health.get("state"), "age_s": round(age_s, 3)})
    return EXIT_OK if healthy else EXIT_RUNTIME


def _cmd_config_show(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from config.show import render_toml  # noqa: PLC0415

    sys.stdout.write(render_toml(args.layers))
    return EXIT_OK


def _cmd_fake_robot(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from drivers.efort.fake_robot import FakeRobot, Faults, serve_fake_robot  # noqa: PLC0415

    faults = Faults(
        **{FAULT_FLAGS[name]: True for name in args.fault or ()},
        alarm=args.alarm,
        status_delay_ms=args.status_delay_ms,
        acknowledge_delay_ms=args.ack_delay_ms,
    )
    host = args.host or config.robot.host
    status_port = config.robot.status_port if args.status_port is None else args.status_port
    modbus_port = config.robot.modbus_port if args.modbus_port is None else args.modbus_port

    def started(robot: FakeRobot) -> None:
        _emit(
            {
                "fake_robot": "serving",
                "host": host,
                "status_port": robot.status_port,
                "modbus_port": robot.modbus_port,
            }
        )
        sys.stdout.flush()

    async def serve() -> None:
        task = asyncio.create_task(
            serve_fake_robot(
                host,
                status_port,
                modbus_port,
                faults=faults,
                speed_mm_s=args.speed_mm_s,
                speed_deg_s=args.speed_deg_s,
                on_started=started,
            )
        )
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):
            await task

    try:
        asyncio.run(serve())
    except OSError as exc:
        _fail(f"rodfeed fake-robot: cannot serve on {host}: {exc.strerror or exc}")
        return EXIT_RUNTIME
    return EXIT_OK


def _cmd_sim_rig(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from drivers.can import CanError  # noqa: PLC0415
    from gateway.demo.sim_rig import SimRigOptions, serve_sim_rig  # noqa: PLC0415

    options = SimRigOptions(
        seed=args.seed,
        duration_s=args.duration,
        plc_every_s=args.plc_every,
        interface=args.interface,
        channel=args.channel,
    )

    def emit(line: dict[str, Any]) -> None:
        _emit(line)
        sys.stdout.flush()  # a reader on a pipe sees each line as it happens

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop.set)
        await serve_sim_rig(config, options, emit, stop)

    try:
        asyncio.run(serve())
    except CanError as exc:
        _fail(f"rodfeed sim-rig: {exc}")
        return EXIT_RUNTIME
    return EXIT_OK


def _cmd_demo(config: RodfeedConfig, args: argparse.Namespace) -> int:
    # rich and the simulation load only for the demo, not for every command.
    interactive = not args.non_interactive and sys.stdout.isatty()
    if args.worked_example:
        from gateway.demo.worked import run_demo  # noqa: PLC0415

        return run_demo(config, args.seed, interactive=interactive)
    from gateway.demo.live import run_live_demo  # noqa: PLC0415

    summary = run_live_demo(config, args.duration, args.seed, interactive)
    if args.non_interactive:
        _emit({"summary": summary})
    return EXIT_OK


def build_parser() -> Parser:
    """The parser over this module's commands, looked up when it is built.

    Each command imports its room when it runs, not this module: `rodfeed run` loads
    neither the offline tools, nor replay, nor commissioning, nor the demos (the daemon's
    memory and start-up; tests/… checks the daemon's modules)."""
    commands: dict[str, Command] = {
        "pose": _cmd_pose,
        "calibrate": _cmd_calibrate,
        "fit": _cmd_fit,
        "predict": _cmd_predict,
        "sign-model": _cmd_sign_model,
        "replay": _cmd_replay,
        "run": _cmd_run,
        "health": _cmd_health,
        "fake-robot": _cmd_fake_robot,
        "demo": _cmd_demo,
        "sim-rig": _cmd_sim_rig,
        "evaluate": _cmd_evaluate,
        "plan": _cmd_plan,
        "simulate": _cmd_simulate,
        "methods": _cmd_methods,
        "values": _cmd_values,
        "command": _cmd_command,
        "dashboard": _cmd_dashboard,
        "commission": _cmd_commission,
        "config show": _cmd_config_show,
    }
    return cli_parser.build_parser(commands)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        # The layers ride along for the commands that name them (run, config show).
        args.layers = load_layers(args.config)
        run: Command = args.run
        return run(args.layers.config, args)
    except UsageError as exc:
        _fail(exc)
        return EXIT_BAD_INPUT
    except (ConfigError, CompensationError) as exc:
        _fail(f"rodfeed: {exc}")
        return EXIT_BAD_INPUT
    except FileStoreError as exc:
        _fail(f"rodfeed: {exc}")
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # A reader that went away (`| head`) is not an error of ours.
        sys.stderr.close()
        return EXIT_OK
    except Exception as exc:
        # A bug of ours: still one line for the operator; the traceback on request.
        if os.environ.get("RODFEED_DEBUG"):
            raise
        _fail(
            f"rodfeed: internal error: {type(exc).__name__}: {exc} "
            "(set RODFEED_DEBUG=1 for the traceback)"
        )
        return EXIT_RUNTIME


def entry() -> NoReturn:
    sys.exit(main())


if __name__ == "__main__":
    entry()
