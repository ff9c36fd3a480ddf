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
import json
import logging
import logging.handlers
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from compensation.errors import CompensationError, InputError
from compensation.sensors import COUNT_MAX, COUNT_MIN
from config import ConfigError, RodfeedConfig, load_config
from drivers.files import FileStoreError
from gateway import offline, replay

EXIT_OK = 0
EXIT_RUNTIME = 1
EXIT_BAD_INPUT = 2

# Argument bounds: what the commands can take, refused by argparse before anything runs.
SPAN_MIN, SPAN_MAX = 1e-3, 1e6
# Each pose of a plan is a greedy step over the ~2000 candidates (compensation.planning).
MAX_BUDGET = 10_000
# A held-out set is drawn and written in memory: a million poses is ~100 MB of CSV.
MAX_RANDOM_POSES = 1_000_000
# The demo builds its whole motion script up front.
MAX_DEMO_S = 86_400.0


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit 2 without the usage dump."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(f"{self.prog}: {message}")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # Python 3.11's argparse drops a lone "--" given as an option's value
        # (`--angle=--`) and hands the command an empty list instead of refusing it.
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


# What ends a line for a reader of stderr (str.splitlines): written escaped, so that an
# error stays one line when it quotes a file name, an argument or a file's content.
_ONE_LINE = str.maketrans({c: repr(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"})


def _fail(message: object) -> None:
    """The one line on stderr of a command that failed."""
    print(str(message).translate(_ONE_LINE), file=sys.stderr)


# A lone surrogate: a file name that is not UTF-8, as Python decodes it from argv.
_SURROGATE = re.compile("[\ud800-\udfff]")


def _emit(obj: dict[str, Any]) -> None:
    text = json.dumps(obj, ensure_ascii=False, allow_nan=False)
    # UTF-8 cannot carry a lone surrogate: it goes out as its JSON escape, which a
    # reader decodes back to the same string.
    sys.stdout.write(_SURROGATE.sub(lambda m: f"\\u{ord(m.group()):04x}", text) + "\n")


def _shown(text: str) -> str:
    """An argument as an error message quotes it: repr, and not the whole of a long one."""
    return repr(text) if len(text) <= 40 else repr(text[:37]) + "…"


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{_shown(text)} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{_shown(text)} is not a finite number")
    return value


def _int(text: str) -> int:
    # Decimal first, so that a count such as 0100 is 100; then 0x…, 0o…, 0b….
    for base in (10, 0):
        try:
            return int(text, base)
        except ValueError:
            continue
    raise argparse.ArgumentTypeError(f"{_shown(text)} is not a whole number")


def _float_in(
    low: float | None = None, high: float | None = None, *, above: bool = False
) -> Callable[[str], float]:
    """A finite number in [low, high] (above: greater than low)."""

    def parse(text: str) -> float:
        value = _float(text)
        if low is not None and (value <= low if above else value < low):
            bound = "greater than" if above else "at least"
            raise argparse.ArgumentTypeError(f"{_shown(text)} must be {bound} {low:g}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{_shown(text)} must be at most {high:g}")
        return value

    return parse


def _int_in(low: int, high: int | None, what: str) -> Callable[[str], int]:
    """A whole number in [low, high]; `what` says what it is when it is not."""

    def parse(text: str) -> int:
        value = _int(text)
        if value < low or (high is not None and value > high):
            span = f"{low} to {high}" if high is not None else f"{low} or more"
            raise argparse.ArgumentTypeError(f"{_shown(text)} is not {what}: {span}")
        return value

    return parse


def _span(text: str) -> float:
    """A travel measured with a tape between the two positions: a micrometre to a
    kilometre (or as many degrees). Beyond, k' = S / (n2 − n1) and the factory error
    against it stop being numbers a report can print."""
    value = _float(text)
    if not SPAN_MIN <= abs(value) <= SPAN_MAX:
        raise argparse.ArgumentTypeError(
            f"{_shown(text)} is not a measured travel ({SPAN_MIN:g} to {SPAN_MAX:g} in magnitude)"
        )
    return value


def _port(text: str) -> int:
    value = _int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{_shown(text)} is not a TCP port (0-65535, 0: any free)")
    return value


_count = _int_in(COUNT_MIN, COUNT_MAX, "an encoder count, a signed 32-bit integer")
# numpy takes any whole number of 0 or more as a seed, and refuses the rest.
_seed = _int_in(0, None, "a seed")
_positive = _float_in(0.0, above=True)
_non_negative = _float_in(0.0)


def _cmd_pose(config: RodfeedConfig, args: argparse.Namespace) -> int:
    _emit(offline.pose(config, args.height, args.translation, args.angle))
    return EXIT_OK


def _cmd_calibrate(config: RodfeedConfig, args: argparse.Namespace) -> int:
    _emit(
        offline.calibrate(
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
    method = args.method or config.compensation.default_method
    _emit(offline.fit(config, args.teaching, args.out, method))
    return EXIT_OK


def _cmd_predict(config: RodfeedConfig, args: argparse.Namespace) -> int:
    single = args.input is None
    if single and None in (args.height, args.translation, args.angle):
        raise _UsageError("rodfeed predict: give --height, --translation and --angle, or --input")
    if not single and any(v is not None for v in (args.height, args.translation, args.angle)):
        raise _UsageError("rodfeed predict: --input excludes --height/--translation/--angle")
    params = offline.weights_with_eta(config, args.eta)
    predictor = offline.load_predictor(config, args.model)
    if single:
        queries = [[args.height, args.translation, args.angle]]
    else:
        queries = offline.read_queries(args.input).tolist()
    for answer in offline.predict(config, predictor, np.array(queries, dtype=float), params):
        if single and answer.reason:
            raise InputError(f"{answer.message} (reason 0x{answer.reason:02x})")
        _emit(answer.line)
    return EXIT_OK


def _cmd_plan(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway import commissioning  # noqa: PLC0415

    sensors = commissioning.plan(config, args.budget, args.seed, args.grid, args.random)
    text = commissioning.write_plan(sensors, args.out)
    if text is not None:
        sys.stdout.write(text)
    else:
        _emit({"plan": str(args.out), "poses": len(sensors), "seed": args.seed, "grid": args.grid})
    return EXIT_OK


def _cmd_simulate(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from compensation.teaching import format_teaching_csv  # noqa: PLC0415
    from drivers.files import write_atomic  # noqa: PLC0415
    from gateway import commissioning  # noqa: PLC0415

    teaching = commissioning.simulate(
        config, args.queries, seed=args.seed, structure=args.structure, exact=args.exact
    )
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
    from gateway import commissioning  # noqa: PLC0415

    names = args.method or list(commissioning.DEFAULT_METHODS)
    lines, data = commissioning.evaluate(config, args.teaching, args.heldout, names)
    for line in lines:
        _emit(line)
    if args.report is not None:
        path = commissioning.write_report(
            config, args.report, lines, data, (args.teaching, args.heldout)
        )
        print(f"rodfeed evaluate: report written to {path}", file=sys.stderr)
    return EXIT_OK


def _cmd_methods(config: RodfeedConfig, args: argparse.Namespace) -> int:
    for name, summary in offline.METHODS.items():
        _emit(
            {
                "method": name,
                "summary": summary,
                "default": name == config.compensation.default_method,
            }
        )
    return EXIT_OK


def _cmd_command(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from gateway.operator import run_command  # noqa: PLC0415 - paho only for this command

    status, result = run_command(config, args)
    _emit(result)
    return status


def _cmd_replay(config: RodfeedConfig, args: argparse.Namespace) -> int:
    predictor = replay.load_predictor(config, args.model)
    for line in replay.replay(config, replay.read_log(args.log), predictor):
        _emit(line)
    return EXIT_OK


def _cmd_run(config: RodfeedConfig, args: argparse.Namespace) -> int:
    # The service's modules (asyncio drivers, MQTT) load only for the daemon.
    from gateway.service import Gateway, GatewayFault, Links  # noqa: PLC0415

    _setup_logging(config)

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop.set)
        await Gateway(config, Links.from_config(config)).run(stop)

    from drivers.can import CanError  # noqa: PLC0415
    from drivers.mqtt.link import CommandKeyError  # noqa: PLC0415

    try:
        asyncio.run(serve())
    except CommandKeyError as exc:
        # A configuration error: systemd must not restart it (RestartPreventExitStatus=2).
        _fail(f"rodfeed run: {exc}")
        return EXIT_BAD_INPUT
    except (GatewayFault, CanError, OSError) as exc:
        _fail(f"rodfeed run: {exc}")
        return EXIT_RUNTIME
    return EXIT_OK


def _cmd_health(config: RodfeedConfig, args: argparse.Namespace) -> int:
    """Exit 0 when a running gateway rewrote its health file recently and is not faulted."""
    from gateway.store import StateStore, read_health  # noqa: PLC0415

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
    healthy = age_s <= args.max_age and health.get("state") not in ("fault", "stopping")
    _emit({"healthy": healthy, "state": health.get("state"), "age_s": round(age_s, 3)})
    return EXIT_OK if healthy else EXIT_RUNTIME


def _setup_logging(config: RodfeedConfig) -> None:
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if config.paths.log_dir:
        log_dir = Path(config.paths.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.handlers.WatchedFileHandler(log_dir / "rodfeed.log"))
    logging.basicConfig(
        level=logging.INFO,
        handlers=handlers,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


FAULT_FLAGS = {
    "refuse-status": "refuse_status",
    "refuse-modbus": "refuse_modbus",
    "drop-mid-handshake": "drop_mid_handshake",
    "never-acknowledge": "never_acknowledge",
    "estop": "estop",
    "manual": "manual_mode",
    "servo-off": "servo_off",
}


def _cmd_fake_robot(config: RodfeedConfig, args: argparse.Namespace) -> int:
    from drivers.efort.fake_robot import Faults, serve_fake_robot  # noqa: PLC0415

    faults = Faults(
        **{FAULT_FLAGS[name]: True for name in args.fault or ()},
        alarm=args.alarm,
        status_delay_ms=args.status_delay_ms,
        acknowledge_delay_ms=args.ack_delay_ms,
    )
    host = args.host or config.robot.host
    status_port = config.robot.status_port if args.status_port is None else args.status_port
    modbus_port = config.robot.modbus_port if args.modbus_port is None else args.modbus_port

    def started(robot: Any) -> None:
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


def _cmd_demo(config: RodfeedConfig, args: argparse.Namespace) -> int:
    # rich and the simulation load only for the demo, not for every command.
    interactive = not args.non_interactive and sys.stdout.isatty()
    if args.worked_example:
        from gateway.demo import run_demo  # noqa: PLC0415

        return run_demo(config, args.seed, interactive=interactive)
    from gateway.live_demo import run_live_demo  # noqa: PLC0415

    summary = run_live_demo(config, args.duration, args.seed, interactive)
    if args.non_interactive:
        _emit({"summary": summary})
    return EXIT_OK


Command = Callable[[RodfeedConfig, argparse.Namespace], int]


def build_parser() -> _Parser:
    common = _Parser(add_help=False)
    common.add_argument(
        "--config",
        type=Path,
        metavar="PATH",
        help="TOML configuration (default: the shipped ZDY4500LK setup)",
    )
    parser = _Parser(prog="rodfeed", description="Drill-rod feed positioning for drilling rigs.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("pose", parents=[common], help="theoretical feed pose for sensor values")
    p.add_argument("--height", type=_float, required=True, metavar="H", help="lift, mm")
    p.add_argument("--translation", type=_float, required=True, metavar="L", help="feed, mm")
    p.add_argument("--angle", type=_float, required=True, metavar="T", help="platform, degrees")
    p.set_defaults(run=_cmd_pose)

    p = sub.add_parser("calibrate", parents=[common], help="two-point sensor coefficient")
    p.add_argument("--counts", type=_count, nargs=2, required=True, metavar=("N1", "N2"))
    p.add_argument(
        "--span",
        type=_span,
        required=True,
        metavar="S",
        help="travel measured between the two positions (mm or degrees)",
    )
    p.add_argument(
        "--sensor",
        metavar="NAME",
        help="lift, translation or angle: compare with its factory coefficient",
    )
    p.add_argument(
        "--read",
        type=_count,
        action="append",
        metavar="N",
        help="a count to read with the factory and corrected k (repeatable)",
    )
    p.set_defaults(run=_cmd_calibrate)

    p = sub.add_parser("fit", parents=[common], help="build a compensation model")
    p.add_argument("teaching", type=Path, metavar="TEACH.csv")
    p.add_argument("--out", type=Path, required=True, metavar="MODEL.json")
    p.add_argument("--method", metavar="NAME", help=f"one of: {', '.join(offline.METHODS)}")
    p.set_defaults(run=_cmd_fit)

    p = sub.add_parser("predict", parents=[common], help="compensated feed poses")
    p.add_argument("model", type=Path, metavar="MODEL.json")
    p.add_argument("--height", type=_float, metavar="H")
    p.add_argument("--translation", type=_float, metavar="L")
    p.add_argument("--angle", type=_float, metavar="T")
    p.add_argument("--input", type=Path, metavar="QUERIES.csv")
    p.add_argument("--eta", metavar="E1,E2", help="distance and direction weights, sum 1")
    p.set_defaults(run=_cmd_predict)

    p = sub.add_parser("replay", parents=[common], help="a recorded CAN log through the live path")
    p.add_argument("log", type=Path, metavar="LOG", help="candump -L .log, .asc, .blf, …")
    p.add_argument(
        "--model",
        type=Path,
        metavar="MODEL.json",
        help="compensate with this model (without: theoretical targets)",
    )
    p.set_defaults(run=_cmd_replay)

    p = sub.add_parser("run", parents=[common], help="the gateway daemon")
    p.set_defaults(run=_cmd_run)

    p = sub.add_parser("health", parents=[common], help="is the running gateway healthy?")
    p.add_argument(
        "--max-age",
        type=_non_negative,
        default=10.0,
        metavar="S",
        help="seconds since its last heartbeat (default 10)",
    )
    p.set_defaults(run=_cmd_health)

    p = sub.add_parser("fake-robot", parents=[common], help="the fake EFORT controller")
    p.add_argument("--host", metavar="H", help="address to listen on (default: robot.host)")
    p.add_argument("--status-port", type=_port, metavar="P", help="status telegram port")
    p.add_argument("--modbus-port", type=_port, metavar="Q", help="Modbus TCP mailbox port")
    p.add_argument(
        "--fault",
        action="append",
        choices=sorted(FAULT_FLAGS),
        metavar="NAME",
        help=f"misbehave (repeatable): {', '.join(sorted(FAULT_FLAGS))}",
    )
    p.add_argument("--alarm", metavar="TEXT", help="raise an alarm with this error text")
    p.add_argument("--status-delay-ms", type=_non_negative, default=0.0, metavar="MS")
    p.add_argument("--ack-delay-ms", type=_non_negative, default=0.0, metavar="MS")
    p.add_argument("--speed-mm-s", type=_positive, default=500.0, metavar="V")
    p.add_argument("--speed-deg-s", type=_positive, default=90.0, metavar="W")
    p.set_defaults(run=_cmd_fake_robot)

    p = sub.add_parser("demo", parents=[common], help="the method on a simulated rig")
    p.add_argument("--seed", type=_seed, default=1, metavar="N", help="simulated rig (default 1)")
    p.add_argument(
        "--duration",
        type=_float_in(0.0, MAX_DEMO_S, above=True),
        default=30.0,
        metavar="S",
        help="seconds of rig motion (default 30)",
    )
    p.add_argument(
        "--non-interactive",
        action="store_true",
        help="plain lines and a JSON summary, no live view",
    )
    p.add_argument(
        "--worked-example",
        action="store_true",
        help="only the worked numbers of the method, no live system",
    )
    p.set_defaults(run=_cmd_demo)

    p = sub.add_parser("evaluate", parents=[common], help="errors of methods on held-out poses")
    p.add_argument("teaching", type=Path, metavar="TEACH.csv")
    p.add_argument("heldout", type=Path, metavar="HELDOUT.csv")
    p.add_argument(
        "--method",
        action="append",
        metavar="NAME",
        help=f"repeatable (default: all): {', '.join(offline.METHODS)}",
    )
    p.add_argument("--report", type=Path, metavar="DIR", help="write report.md and plots here")
    p.set_defaults(run=_cmd_evaluate)

    p = sub.add_parser("plan", parents=[common], help="sensor positions worth teaching")
    p.add_argument(
        "--budget",
        type=_int_in(1, MAX_BUDGET, "a number of poses"),
        metavar="N",
        help="how many poses to teach",
    )
    p.add_argument("--grid", action="store_true", help="the paper's full grid instead")
    p.add_argument(
        "--random",
        type=_int_in(1, MAX_RANDOM_POSES, "a number of poses"),
        metavar="N",
        help="N uniformly random positions instead (a held-out set)",
    )
    p.add_argument("--seed", type=_seed, default=0, metavar="N")
    p.add_argument("--out", type=Path, metavar="PLAN.csv", help="(default: stdout)")
    p.set_defaults(run=_cmd_plan)

    p = sub.add_parser(
        "simulate", parents=[common], help="the simulated rig teaches a plan (or gives true poses)"
    )
    p.add_argument("queries", type=Path, metavar="QUERIES.csv", help="true sensor positions")
    p.add_argument("--out", type=Path, required=True, metavar="TEACH.csv")
    p.add_argument("--seed", type=_seed, default=1, metavar="N", help="which simulated rig")
    p.add_argument("--structure", choices=("geometric", "compliant"), default="geometric")
    p.add_argument(
        "--exact", action="store_true", help="no teaching noise: the true poses (a held-out set)"
    )
    p.set_defaults(run=_cmd_simulate)

    p = sub.add_parser("methods", parents=[common], help="list the compensation methods")
    p.set_defaults(run=_cmd_methods)

    p = sub.add_parser(
        "command", parents=[common], help="send one MQTT command to the gateway, print its result"
    )
    p.add_argument("name", metavar="NAME", help="feed, unload, abort, teach, zero, refit, reload")
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="e.g. sensor=lift value=150")
    p.add_argument("--key-file", type=Path, metavar="K", help="sign with this command key")
    p.add_argument(
        "--timeout",
        type=_float_in(0.0, 3600.0, above=True),
        default=60.0,
        metavar="S",
        help="seconds to wait for the result (default 60)",
    )
    p.set_defaults(run=_cmd_command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        config = load_config(args.config)
        run: Command = args.run
        return run(config, args)
    except _UsageError as exc:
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
