"""The `rodfeed` command line's grammar: every command, its arguments, and the types
that refuse what a command cannot take before anything runs (exit 2, one line).

`build_parser(commands)` takes the table of commands (`gateway.cli.main.COMMANDS`: name →
function) and returns the parser; the functions are the CLI's, the words are here.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NoReturn, TypeAlias

from compensation.sensors import COUNT_MAX, COUNT_MIN
from config import RodfeedConfig
from config.base import LINE_FIT_NAMES, METHOD_NAMES
from gateway import __version__

Command = Callable[[RodfeedConfig, argparse.Namespace], int]

# Argument bounds: what the commands can take, refused by argparse before anything runs.
SPAN_MIN, SPAN_MAX = 1e-3, 1e6
# Each pose of a plan is a greedy step over the ~2000 candidates (compensation.planning).
MAX_BUDGET = 10_000
# A held-out set is drawn and written in memory: a million poses is ~100 MB of CSV.
MAX_RANDOM_POSES = 1_000_000
# The demo builds its whole motion script up front.
MAX_DEMO_S = 86_400.0
# `rodfeed run --log-level`: logging's levels, by the names operators type.
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")


class UsageError(Exception):
    pass


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit 2 without the usage dump."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # Python 3.11's argparse drops a lone "--" given as an option's value
        # (`--angle=--`) and hands the command an empty list instead of refusing it.
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
        return super()._get_values(action, arg_strings)


def shown(text: str) -> str:
    """An argument as an error message quotes it: repr, and not the whole of a long one."""
    return repr(text) if len(text) <= 40 else repr(text[:37]) + "…"


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{shown(text)} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{shown(text)} is not a finite number")
    return value


def _int(text: str) -> int:
    # Decimal first, so that a count such as 0100 is 100; then 0x…, 0o…, 0b….
    for base in (10, 0):
        try:
            return int(text, base)
        except ValueError:
            continue
    raise argparse.ArgumentTypeError(f"{shown(text)} is not a whole number")


def _float_in(
    low: float | None = None, high: float | None = None, *, above: bool = False
) -> Callable[[str], float]:
    """A finite number in [low, high] (above: greater than low)."""

    def parse(text: str) -> float:
        value = _float(text)
        if low is not None and (value <= low if above else value < low):
            bound = "greater than" if above else "at least"
            raise argparse.ArgumentTypeError(f"{shown(text)} must be {bound} {low:g}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{shown(text)} must be at most {high:g}")
        return value

    return parse


def _int_in(low: int, high: int | None, what: str) -> Callable[[str], int]:
    """A whole number in [low, high]; `what` says what it is when it is not."""

    def parse(text: str) -> int:
        value = _int(text)
        if value < low or (high is not None and value > high):
            span = f"{low} to {high}" if high is not None else f"{low} or more"
            raise argparse.ArgumentTypeError(f"{shown(text)} is not {what}: {span}")
        return value

    return parse


def _span(text: str) -> float:
    """A travel measured with a tape between the two positions: a micrometre to a
    kilometre (or as many degrees). Beyond, k' = S / (n2 − n1) and the factory error
    against it stop being numbers a report can print."""
    value = _float(text)
    if not SPAN_MIN <= abs(value) <= SPAN_MAX:
        raise argparse.ArgumentTypeError(
            f"{shown(text)} is not a measured travel ({SPAN_MIN:g} to {SPAN_MAX:g} in magnitude)"
        )
    return value


def _port(text: str) -> int:
    value = _int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{shown(text)} is not a TCP port (0-65535, 0: any free)")
    return value


_count = _int_in(COUNT_MIN, COUNT_MAX, "an encoder count, a signed 32-bit integer")
# numpy takes any whole number of 0 or more as a seed, and refuses the rest.
_seed = _int_in(0, None, "a seed")
_positive = _float_in(0.0, above=True)
_non_negative = _float_in(0.0)


FAULT_FLAGS = {
    "refuse-status": "refuse_status",
    "refuse-modbus": "refuse_modbus",
    "drop-mid-handshake": "drop_mid_handshake",
    "never-acknowledge": "never_acknowledge",
    "estop": "estop",
    "manual": "manual_mode",
    "servo-off": "servo_off",
}


# argparse names no public type for what add_subparsers returns.
Subparsers: TypeAlias = "argparse._SubParsersAction[Parser]"
# A command's grammar: its subparser added to `sub`, `run` its function.
Grammar: TypeAlias = Callable[[Subparsers, "Parser", Command], None]


def _pose(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("pose", parents=[common], help="theoretical feed pose for sensor values")
    p.add_argument("--height", type=_float, required=True, metavar="H", help="lift, mm")
    p.add_argument("--translation", type=_float, required=True, metavar="L", help="feed, mm")
    p.add_argument("--angle", type=_float, required=True, metavar="T", help="platform, degrees")
    p.set_defaults(run=run)


def _calibrate(sub: Subparsers, common: Parser, run: Command) -> None:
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
    p.set_defaults(run=run)


def _fit(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("fit", parents=[common], help="build a compensation model")
    p.add_argument("teaching", type=Path, metavar="TEACH.csv")
    p.add_argument("--out", type=Path, required=True, metavar="MODEL.json")
    p.add_argument("--method", metavar="NAME", help=f"one of: {', '.join(METHOD_NAMES)}")
    p.add_argument(
        "--line-fit",
        choices=LINE_FIT_NAMES,
        help="the paper method's boundary-line fit (default: [compensation] line_fit, "
        "regularized); as-printed is the paper's Kabsch exactly as printed",
    )
    p.add_argument(
        "--sign-key",
        type=Path,
        metavar="KEY.pem",
        help="sign the model with this private key (Ed25519 PEM, the commissioning authority's)",
    )
    p.add_argument(
        "--allow-far",
        action="store_true",
        help="fit rows farther from their theoretical pose than [teaching] "
        "max_deviation_mm/_deg (refused otherwise, each named)",
    )
    p.set_defaults(run=run)


def _sign_model(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser(
        "sign-model",
        parents=[common],
        help="sign a compensation model in place with the authority's key",
    )
    p.add_argument("model", type=Path, metavar="MODEL.json")
    p.add_argument(
        "--key",
        type=Path,
        required=True,
        metavar="KEY.pem",
        help="the commissioning authority's private key (Ed25519 PEM, mode 600)",
    )
    p.set_defaults(run=run)


def _predict(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("predict", parents=[common], help="compensated feed poses")
    p.add_argument("model", type=Path, metavar="MODEL.json")
    p.add_argument("--height", type=_float, metavar="H")
    p.add_argument("--translation", type=_float, metavar="L")
    p.add_argument("--angle", type=_float, metavar="T")
    p.add_argument("--input", type=Path, metavar="QUERIES.csv")
    p.add_argument("--eta", metavar="E1,E2", help="distance and direction weights, sum 1")
    p.set_defaults(run=run)


def _replay(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("replay", parents=[common], help="a recorded CAN log through the live path")
    p.add_argument("log", type=Path, metavar="LOG", help="candump -L .log, .asc, .blf, …")
    p.add_argument(
        "--model",
        type=Path,
        metavar="MODEL.json",
        help="compensate with this model (without: theoretical targets)",
    )
    p.add_argument(
        "--summary",
        action="store_true",
        help='end with a {"summary": …} line: frames, malformed frames skipped, requests',
    )
    p.set_defaults(run=run)


def _run(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("run", parents=[common], help="the gateway daemon")
    p.add_argument(
        "--log-level",
        choices=LOG_LEVELS,
        default="info",
        type=str.lower,
        help="the least severe lines logged (default info)",
    )
    p.set_defaults(run=run)


def _config(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("config", help="the configuration")
    config_sub = p.add_subparsers(dest="config_command", metavar="ACTION", parser_class=Parser)
    config_sub.required = True
    p = config_sub.add_parser(
        "show", parents=[common], help="the effective configuration, each value's origin"
    )
    p.set_defaults(run=run)


def _health(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("health", parents=[common], help="is the running gateway healthy?")
    p.add_argument(
        "--max-age",
        type=_non_negative,
        default=10.0,
        metavar="S",
        help="seconds since its last heartbeat (default 10)",
    )
    p.set_defaults(run=run)


def _fake_robot(sub: Subparsers, common: Parser, run: Command) -> None:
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
    p.set_defaults(run=run)


def _sim_rig(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser(
        "sim-rig", parents=[common], help="the simulated rig on a CAN bus, for `rodfeed run`"
    )
    p.add_argument(
        "--interface",
        metavar="I",
        help="python-can interface (default: can.interface); udp_multicast without CAN",
    )
    p.add_argument("--channel", metavar="C", help="its channel (default: can.channel)")
    p.add_argument("--seed", type=_seed, default=1, metavar="N", help="simulated rig (default 1)")
    p.add_argument(
        "--duration",
        type=_float_in(0.0, MAX_DEMO_S, above=True),
        metavar="S",
        help="seconds to run (default: until stopped)",
    )
    p.add_argument(
        "--plc-every",
        type=_float_in(0.0, MAX_DEMO_S, above=True),
        metavar="S",
        help="the PLC asks for a feed at a stop every S seconds (default: never)",
    )
    p.set_defaults(run=run)


def _demo(sub: Subparsers, common: Parser, run: Command) -> None:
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
    p.set_defaults(run=run)


def _evaluate(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("evaluate", parents=[common], help="errors of methods on held-out poses")
    p.add_argument("teaching", type=Path, metavar="TEACH.csv")
    p.add_argument("heldout", type=Path, metavar="HELDOUT.csv")
    p.add_argument(
        "--method",
        action="append",
        metavar="NAME",
        help=f"repeatable (default: all): {', '.join(METHOD_NAMES)}",
    )
    p.add_argument("--report", type=Path, metavar="DIR", help="write report.md and plots here")
    p.set_defaults(run=run)


def _plan(sub: Subparsers, common: Parser, run: Command) -> None:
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
    p.set_defaults(run=run)


def _simulate(sub: Subparsers, common: Parser, run: Command) -> None:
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
    p.set_defaults(run=run)


def _methods(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser("methods", parents=[common], help="list the compensation methods")
    p.set_defaults(run=run)


def _values(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser(
        "values",
        parents=[common],
        help="the rig's values and commands as every face names them (JSON lines)",
    )
    p.add_argument(
        "--markdown", action="store_true", help="the table of docs/rig-values.md instead"
    )
    p.set_defaults(run=run)


def _command(sub: Subparsers, common: Parser, run: Command) -> None:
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
    p.set_defaults(run=run)


def _dashboard(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser(
        "dashboard", parents=[common], help="the operators' web page, a client of the broker"
    )
    p.add_argument("--host", metavar="H", help="address to listen on (default: dashboard.host)")
    p.add_argument(
        "--port", type=_port, metavar="P", help="port (default: dashboard.port; 0: any free)"
    )
    p.add_argument(
        "--hash-password",
        action="store_true",
        help="read the operator's password (terminal or stdin), print its hash and exit",
    )
    p.set_defaults(run=run)


def _commission(sub: Subparsers, common: Parser, run: Command) -> None:
    p = sub.add_parser(
        "commission", parents=[common], help="the commissioning guide through a plan (§13)"
    )
    p.add_argument("plan", type=Path, metavar="PLAN.csv", help="a plan of `rodfeed plan`")
    p.add_argument(
        "--auto", action="store_true", help="teach by itself once within tolerance and still"
    )
    p.add_argument(
        "--tolerance-mm", type=_positive, default=1.0, metavar="X", help="H and L (default 1)"
    )
    p.add_argument(
        "--tolerance-deg", type=_positive, default=0.2, metavar="Y", help="θ (default 0.2)"
    )
    p.add_argument(
        "--keep-back-every",
        type=_int_in(0, None, "a number of poses"),
        default=5,
        metavar="N",
        help="keep one pose in N back to check the fit, those best covered (0: none; default 5)",
    )
    p.add_argument("--key-file", type=Path, metavar="K", help="sign with this command key")
    p.set_defaults(run=run)


# Each command's grammar, in the order `rodfeed --help` lists them.
GRAMMARS: dict[str, Grammar] = {
    "pose": _pose,
    "calibrate": _calibrate,
    "fit": _fit,
    "sign-model": _sign_model,
    "predict": _predict,
    "replay": _replay,
    "run": _run,
    "config show": _config,
    "health": _health,
    "fake-robot": _fake_robot,
    "sim-rig": _sim_rig,
    "demo": _demo,
    "evaluate": _evaluate,
    "plan": _plan,
    "simulate": _simulate,
    "methods": _methods,
    "values": _values,
    "command": _command,
    "dashboard": _dashboard,
    "commission": _commission,
}


def build_parser(commands: Mapping[str, Command]) -> Parser:
    common = Parser(add_help=False)
    common.add_argument(
        "--config",
        type=Path,
        metavar="PATH",
        help="TOML configuration (default: the shipped ZDY4500LK setup)",
    )
    parser = Parser(prog="rodfeed", description="Drill-rod feed positioning for drilling rigs.")
    parser.add_argument("--version", action="version", version=f"rodfeed {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    for name, grammar in GRAMMARS.items():
        grammar(sub, common, commands[name])
    return parser
