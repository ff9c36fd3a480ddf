"""Interfaces §2 and §14: no input can break the command line.

Invariant suites (tests/envelope/__init__.py) that throw generated arguments and file contents
at `gateway.cli.main.main`, in-process for speed, and assert on every example:

* the exit status is 0 or 2 (1 only where the command reports a runtime state:
  `health` of a gateway that is not healthy);
* on 2, stderr is exactly one line, starting with "rodfeed", with neither a traceback
  nor "internal error" (a bug of ours);
* on 0, stderr is empty (but for `replay`'s one summary line) and every stdout line is
  a JSON object (the query CSV of `plan` without `--out` parses as one).

Warnings and library log records reach stderr in a real run, so they are captured
into stderr here too. Commands that start something long-running (`run`, `demo`,
`fake-robot`) get only argument sets that must be refused, and a tripwire fails the
test if one of them gets as far as starting anyway.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import logging
import os
import re
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.model_file import CHECKSUM_KEY, content_checksum
from compensation.teaching import (
    TEACHING_COLUMNS,
    format_query_csv,
    format_teaching_csv,
    parse_query_csv,
)
from gateway.cli import main as cli
from tests.envelope import envelope
from tests.support.cli import INTERIOR
from tests.support.paths import CAN_LOGS
from tests.support.rig import make_teaching, random_sensors, rigid_error

FIXTURES = CAN_LOGS
LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")


# --- running the command line in-process ------------------------------------------------


class WouldStart(BaseException):
    """A long-running command got past its argument checks (BaseException: not an
    `Exception`, so the CLI cannot turn it into an internal error)."""


@dataclass(frozen=True)
class Outcome:
    argv: list[str]
    status: int
    stdout: str
    stderr: str

    def __str__(self) -> str:
        return (
            f"argv={self.argv!r}\nstatus={self.status}\nstderr={self.stderr!r}\n"
            f"stdout={self.stdout[:400]!r}"
        )


def run_cli(argv: list[str]) -> Outcome:
    # Streams as a terminal's: stdout takes UTF-8 only (a lone surrogate is an error),
    # stderr escapes what it cannot encode.
    out_bytes, err_bytes = io.BytesIO(), io.BytesIO()
    out = io.TextIOWrapper(out_bytes, encoding="utf-8", errors="strict", newline="\n")
    err = io.TextIOWrapper(err_bytes, encoding="utf-8", errors="backslashreplace", newline="\n")
    with (
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
        warnings.catch_warnings(record=True) as caught,
    ):
        # A real run prints the warnings Python shows by default on stderr (pytest would
        # swallow them); ResourceWarning and the deprecations it does not show.
        warnings.simplefilter("always")
        for category in (ResourceWarning, DeprecationWarning, PendingDeprecationWarning):
            warnings.simplefilter("ignore", category)
        # Library log records go to stderr as in a real run (Python's last resort
        # handler), not to pytest's capture on the root logger.
        root_handlers, logging.root.handlers = logging.root.handlers, []
        try:
            status = cli.main(argv)
        except WouldStart as exc:
            raise AssertionError(f"{exc}: {argv!r}") from None
        except SystemExit as exc:  # argparse's --help exits: the suites do not ask for it
            status = -1000 if not isinstance(exc.code, int) else exc.code
        finally:
            logging.root.handlers = root_handlers
    out.flush()
    err.flush()
    stderr = err_bytes.getvalue().decode() + "".join(
        warnings.formatwarning(w.message, w.category, w.filename, w.lineno) for w in caught
    )
    return Outcome(list(argv), status, out_bytes.getvalue().decode(), stderr)


def _reject_constant(token: str) -> Any:
    raise ValueError(f"{token} in JSON output")


def assert_json_lines(outcome: Outcome) -> None:
    for line in outcome.stdout.split("\n")[:-1]:
        try:
            value = json.loads(line, parse_constant=_reject_constant)
        except ValueError as exc:
            raise AssertionError(f"stdout line is not JSON ({exc}): {line!r}\n{outcome}") from None
        assert isinstance(value, dict), outcome
    assert outcome.stdout == "" or outcome.stdout.endswith("\n"), outcome


REPLAY_SUMMARY = re.compile(
    r"rodfeed replay: \d+ frames, \d+ malformed and skipped( \(first: [^\n]*\))?, "
    r"\d+ requests \(\d+ retransmissions\)\n"
)


def assert_envelope(outcome: Outcome) -> None:
    """The invariants of the module docstring."""
    assert outcome.status in (0, 2), str(outcome)
    if outcome.status == 2:
        lines = outcome.stderr.splitlines()
        assert len(lines) == 1, str(outcome)
        assert outcome.stderr.endswith("\n"), str(outcome)
        assert lines[0].startswith("rodfeed"), str(outcome)
        assert "Traceback" not in outcome.stderr, str(outcome)
        assert "internal error" not in outcome.stderr, str(outcome)
    elif outcome.argv and outcome.argv[0] == "replay":
        # replay's one account of what it read (interfaces §11), nothing else.
        assert REPLAY_SUMMARY.fullmatch(outcome.stderr), str(outcome)
    else:
        assert outcome.stderr == "", str(outcome)
    assert_json_lines(outcome)


@pytest.fixture(scope="module", autouse=True)
def _isolated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """No RODFEED_* variable of the developer's shell, the tripwires, and a scratch
    working directory: a generated relative path (an --out of junk) lands there."""

    def tripwire(what: str) -> Callable[..., Any]:
        def fire(*args: Any, **kwargs: Any) -> Any:
            raise WouldStart(f"{what} was started: its arguments should have been refused")

        return fire

    import drivers.efort.fake_robot  # noqa: PLC0415
    import gateway.demo.live  # noqa: PLC0415
    import gateway.demo.worked  # noqa: PLC0415
    import gateway.telemetry.logs  # noqa: PLC0415

    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("cwd"))
        for name in [k for k in os.environ if k.startswith("RODFEED_")]:
            mp.delenv(name)
        mp.setattr(gateway.demo.live, "run_live_demo", tripwire("the live demo"))
        mp.setattr(gateway.demo.worked, "run_demo", tripwire("the worked example"))
        mp.setattr(drivers.efort.fake_robot, "serve_fake_robot", tripwire("the fake robot"))
        # The daemon's first step once its arguments and configuration are taken.
        mp.setattr(gateway.telemetry.logs, "setup_logging", tripwire("the gateway daemon"))
        yield


# --- the files the suites start from ------------------------------------------------------


class Files:
    """The files the suites start from. (Not a dataclass: hypothesis would print all of
    it, logs included, with every failing example.)"""

    root: Path
    teach: Path  # every boundary line taught, 380 rows
    teach_text: str
    small: Path  # one translation per node, 95 rows: quick for `kinematic`
    small_text: str
    queries: Path
    queries_text: str
    model: Path  # paper, fitted by `rodfeed fit`
    model_doc: dict[str, Any]
    kinematic: Path  # kinematic, fitted by `rodfeed fit`
    kinematic_doc: dict[str, Any]
    config: Path  # state_dir in root, with a fresh health.json
    config_text: str
    logs: dict[str, bytes]  # suffix (".asc", ".log.gz", …) -> a real log in that format
    scratch: Path  # a directory the suites write generated files into

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)

    def __repr__(self) -> str:
        return f"Files({self.root})"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory, chain: Chain, grid: SectorGrid) -> Files:
    root = tmp_path_factory.mktemp("cli-envelope")
    scratch = root / "scratch"
    scratch.mkdir()
    teach_text = format_teaching_csv(make_teaching(chain, grid, rigid_error()))
    small_text = format_teaching_csv(
        make_teaching(chain, grid, rigid_error(), translations_mm=(0.0,))
    )
    (root / "teach.csv").write_text(teach_text)
    (root / "small.csv").write_text(small_text)
    queries_text = format_query_csv(random_sensors(12, np.random.default_rng(7)))
    (root / "queries.csv").write_text(queries_text)
    for name, teach, method in (
        ("model.json", "teach.csv", "paper"),
        ("kinematic.json", "small.csv", "kinematic"),
    ):
        fitted = run_cli(["fit", str(root / teach), "--out", str(root / name), "--method", method])
        assert fitted.status == 0, str(fitted)
    state = root / "state"
    state.mkdir()
    (state / "health.json").write_text(json.dumps({"time": time.time() + 3600, "state": "idle"}))
    config_text = f'[paths]\nstate_dir = "{state}"\n'
    (root / "rig.toml").write_text(config_text)
    return Files(
        root=root,
        teach=root / "teach.csv",
        teach_text=teach_text,
        small=root / "small.csv",
        small_text=small_text,
        queries=root / "queries.csv",
        queries_text=queries_text,
        model=root / "model.json",
        model_doc=json.loads((root / "model.json").read_text()),
        kinematic=root / "kinematic.json",
        kinematic_doc=json.loads((root / "kinematic.json").read_text()),
        config=root / "rig.toml",
        config_text=config_text,
        logs=_real_logs(root / "logs"),
        scratch=scratch,
    )


def _real_logs(directory: Path) -> dict[str, bytes]:
    """tests/fixtures/can/feed_ok.log written again by python-can in every format it
    writes here (.mf4 needs asammdf, which is not installed: garbage only)."""
    directory.mkdir()
    messages = list(can.LogReader(str(FIXTURES / "feed_ok.log")))[:400]
    out = {".log": (FIXTURES / "feed_ok.log").read_bytes()}
    for suffix in (".asc", ".blf", ".csv", ".db", ".trc", ".asc.gz", ".log.gz", ".csv.gz"):
        path = directory / f"real{suffix}"
        with can.Logger(str(path)) as logger:
            for message in messages:
                logger.on_message_received(message)
        out[suffix] = path.read_bytes()
    return out


# --- values for arguments ---------------------------------------------------------------

HUGE_INTS = (2**31 - 1, 2**31, -(2**31), -(2**31) - 1, 2**63, 2**64, 10**400, -(10**400))
SPECIAL_NUMBERS = ("nan", "-nan", "inf", "-inf", "Infinity", "1e400", "-1e400", "1e-400")
SPECIAL_NUMBERS += ("1e308", "-0", "0", "0.0", "5e-324", "1e30", "-1e30")
ODD_TEXT = ("", " ", "١٢", "½", "1,5", " 1 ", "0x1p3", "1_0", "0x10", "010", "--", "-")
ODD_TEXT += ("=", "\n", "1\n2", "\u2028", "é", "🦀", "\udcff", "x" * 300)
# What a real argv can hold: no NUL, no surrogates but the escapes of undecodable bytes.
argv_text = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
    max_size=12,
)
int_text = st.one_of(
    st.integers().map(str),
    st.sampled_from(HUGE_INTS).map(str),
    st.integers(-(10**30), 10**30).map(hex),
)
float_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(SPECIAL_NUMBERS),
)
junk_text = st.one_of(st.sampled_from(ODD_TEXT), argv_text)
any_value = st.one_of(float_text, int_text, junk_text)


def sane(low: float, high: float) -> st.SearchStrategy[str]:
    return st.floats(low, high).map(repr)


def sane_int(low: int, high: int) -> st.SearchStrategy[str]:
    return st.integers(low, high).map(str)


def maybe(good: st.SearchStrategy[str], weight: int = 3) -> st.SearchStrategy[str]:
    """Mostly a good value, sometimes anything."""
    return st.sampled_from([True] * weight + [False]).flatmap(lambda ok: good if ok else any_value)


@st.composite
def option(draw: st.DrawFn, name: str, values: st.SearchStrategy[str], nargs: int = 1) -> list[str]:
    """The tokens of one option: usually `name value`, else left out, without its value,
    repeated, or as `name=value`."""
    mode = draw(st.sampled_from(["usual"] * 8 + ["omit", "bare", "twice", "equals"]))
    one = [name, *(draw(values) for _ in range(nargs))]
    if mode == "omit":
        return []
    if mode == "bare":
        return [name]
    if mode == "twice":
        return [*one, name, *(draw(values) for _ in range(nargs))]
    if mode == "equals" and nargs == 1:
        return [f"{name}={one[1]}"]
    return one


@st.composite
def command_line(
    draw: st.DrawFn,
    command: str,
    positionals: list[st.SearchStrategy[str]],
    options: list[st.SearchStrategy[list[str]]],
    known: tuple[str, ...],
) -> list[str]:
    """`command`, its positionals, its options in any order, and now and then noise: an
    unknown option, an extra positional, a missing positional."""
    argv = [command, *(draw(p) for p in positionals)]
    groups = [draw(o) for o in options]
    argv += [token for group in draw(st.permutations(groups)) for token in group]
    noise = draw(st.sampled_from(["none"] * 6 + ["unknown", "extra", "drop"]))
    if noise == "unknown":
        name = "--" + draw(argv_text.filter(lambda t: t and not t.startswith("-")))
        # Not a prefix of a known option: argparse would take the abbreviation.
        assume(not any(k.startswith(name) for k in (*known, "--help", "--config")))
        argv.insert(draw(st.integers(1, len(argv))), name)
    elif noise == "extra":
        argv.append(draw(argv_text))
    elif noise == "drop" and positionals:
        del argv[1]
    return argv


def config_option(files: Files) -> st.SearchStrategy[list[str]]:
    return st.sampled_from(
        [[], [], [], ["--config", str(files.config)], ["--config", str(files.root / "none")]]
    )


def existing_file(files: Files, *good: Path) -> st.SearchStrategy[str]:
    """A file argument: mostly the good ones, else one that cannot be used."""
    (files.root / "empty").write_text("")
    (files.root / "binary").write_bytes(bytes(range(256)) * 4)
    bad = [
        files.root / "missing.csv",
        files.root,
        files.root / "empty",
        files.root / "binary",
        Path(""),
        files.root / "dir\nwith newline" / "x.csv",
    ]
    return st.sampled_from([str(p) for p in good] * 3 + [str(p) for p in bad])


Options = list[st.SearchStrategy[list[str]]]


def arguments(
    data: st.DataObject,
    files: Files,
    command: str,
    positionals: list[st.SearchStrategy[str]],
    options: Options,
    known: tuple[str, ...],
) -> list[str]:
    """A `command_line` drawn from `data`, with `config_option` last among its options."""
    return data.draw(command_line(command, positionals, [*options, config_option(files)], known))


# A query's three options (pose, predict): mostly a sane value.
QUERY_OPTIONS: Options = [
    option("--height", maybe(sane(-50, 450))),
    option("--translation", maybe(sane(-500, 500))),
    option("--angle", maybe(sane(-100, 100))),
]
QUERY_NAMES = ("--height", "--translation", "--angle")


# --- argument suites -----------------------------------------------------------------------


@envelope(examples=400)
@given(data=st.data())
def test_pose_arguments(files: Files, data: st.DataObject) -> None:
    assert_envelope(run_cli(arguments(data, files, "pose", [], QUERY_OPTIONS, QUERY_NAMES)))


@envelope(examples=400)
@given(data=st.data())
def test_calibrate_arguments(files: Files, data: st.DataObject) -> None:
    count = maybe(st.one_of(sane_int(-(2**31), 2**31 - 1), sane_int(-100, 10_000)))
    sensor = maybe(st.sampled_from(["lift", "height", "translation", "angle", "x"]))
    options: Options = [
        option("--counts", count, nargs=2),
        option("--span", maybe(st.one_of(sane(-1000, 1000), float_text))),
        option("--sensor", sensor),
        option("--read", count),
        option("--read", count),
    ]
    known = ("--counts", "--span", "--sensor", "--read")
    assert_envelope(run_cli(arguments(data, files, "calibrate", [], options, known)))


@envelope(examples=250)
@given(data=st.data())
def test_predict_arguments(files: Files, data: st.DataObject) -> None:
    eta = st.one_of(
        st.tuples(sane(0, 1), sane(0, 1)).map(",".join),
        st.floats(0, 1).map(lambda e: f"{e!r},{1 - e!r}"),
        st.tuples(any_value, any_value).map(",".join),
        junk_text,
    )
    options: Options = [
        *QUERY_OPTIONS,
        st.one_of(st.just([]), option("--input", existing_file(files, files.queries))),
        st.one_of(st.just([]), option("--eta", eta)),
    ]
    model = existing_file(files, files.model, files.kinematic)
    known = (*QUERY_NAMES, "--input", "--eta")
    assert_envelope(run_cli(arguments(data, files, "predict", [model], options, known)))


@envelope(examples=100)
@given(data=st.data())
def test_fit_arguments(files: Files, data: st.DataObject) -> None:
    teaching = data.draw(st.sampled_from([files.teach, files.small]))
    link = files.scratch / f"link-to-{teaching.name}"
    if not link.exists():
        link.symlink_to(teaching)
    # --out is a new file, or the teaching file itself under another spelling.
    out = st.sampled_from(
        [str(files.scratch / "fit.json")] * 4
        + [str(teaching), f"{teaching.parent}/./{teaching.name}", str(link)]
    )
    options: Options = [
        option("--out", out),
        # Not auto or kinematic+gp here: seconds per fit.
        option("--method", maybe(st.sampled_from(["paper", "kinematic"]), weight=5)),
    ]
    teach = st.one_of(st.just(str(teaching)), existing_file(files))
    argv = arguments(data, files, "fit", [teach], options, ("--out", "--method"))
    assume(argv.count("kinematic") + argv.count("--method=kinematic") <= 1)
    before = teaching.read_bytes()
    outcome = run_cli(argv)
    assert_envelope(outcome)
    assert teaching.read_bytes() == before, f"fit overwrote its input {teaching}: {argv}"


@envelope(examples=100)
@given(data=st.data())
def test_replay_arguments(files: Files, data: st.DataObject) -> None:
    logs = [FIXTURES / f"{name}.log" for name in ("feed_ok", "malformed", "retransmission")]
    model = option("--model", existing_file(files, files.model, files.kinematic))
    options: Options = [st.one_of(st.just([]), model)]
    log = existing_file(files, *logs)
    assert_envelope(run_cli(arguments(data, files, "replay", [log], options, ("--model",))))


def assert_plan_envelope(outcome: Outcome) -> None:
    """`plan` without `--out` prints its query CSV, with `--out` a JSON line."""
    if outcome.status == 0 and not outcome.stdout.startswith("{"):
        assert outcome.stderr == "", str(outcome)
        parse_query_csv(outcome.stdout, "plan output")
        return
    assert_envelope(outcome)


@envelope(examples=100)
@given(data=st.data())
def test_plan_arguments(files: Files, data: st.DataObject) -> None:
    # A plan of N poses takes N greedy steps: keep the N that would be accepted small.
    size = st.one_of(sane_int(-2, 6), st.sampled_from(HUGE_INTS).map(str), junk_text, float_text)
    options: Options = [
        option("--budget", size),
        st.sampled_from([[], [], ["--grid"], ["--grid", "x"]]),
        st.one_of(st.just([]), option("--random", size)),
        option("--seed", maybe(sane_int(0, 2**70))),
        option("--out", st.just(str(files.scratch / "plan.csv"))),
    ]
    known = ("--budget", "--grid", "--random", "--seed", "--out")
    assert_plan_envelope(run_cli(arguments(data, files, "plan", [], options, known)))


@envelope(examples=100)
@given(data=st.data())
def test_simulate_arguments(files: Files, data: st.DataObject) -> None:
    options: Options = [
        option("--out", st.just(str(files.scratch / "simulated.csv"))),
        option("--seed", maybe(sane_int(0, 2**70))),
        option("--structure", maybe(st.sampled_from(["geometric", "compliant"]))),
        st.sampled_from([[], ["--exact"], ["--exact=1"]]),
    ]
    queries = existing_file(files, files.queries)
    known = ("--out", "--seed", "--structure", "--exact")
    assert_envelope(run_cli(arguments(data, files, "simulate", [queries], options, known)))


@envelope(examples=40)
@given(data=st.data())
def test_evaluate_arguments(files: Files, data: st.DataObject) -> None:
    teaching = [existing_file(files, files.small), existing_file(files, files.teach)]
    # Only the quick method: kinematic+gp and auto take seconds.
    method = option("--method", maybe(st.just("paper"), weight=5))
    argv = arguments(data, files, "evaluate", teaching, [method], ("--method", "--report"))
    assume("--method" in argv or any(a.startswith("--method=") for a in argv))
    assert_envelope(run_cli(argv))


@envelope(examples=150)
@given(data=st.data())
def test_methods_and_health_arguments(files: Files, data: st.DataObject) -> None:
    command = data.draw(st.sampled_from(["methods", "health"]))
    options: Options = [config_option(files)]
    if command == "health":
        options.append(option("--max-age", maybe(sane(0, 1e6))))
    argv = data.draw(command_line(command, [], options, ("--max-age",)))
    outcome = run_cli(argv)
    if command == "health" and outcome.status == 1:
        # Not healthy (no gateway in this state_dir, or too old): a state, not an error.
        assert outcome.stderr == "", str(outcome)
        assert_json_lines(outcome)
        assert json.loads(outcome.stdout)["healthy"] is False, str(outcome)
        return
    assert_envelope(outcome)


# --- the long-running commands: arguments that must be refused -------------------------------


@st.composite
def refused_long_running(draw: st.DrawFn, files: Files) -> list[str]:
    """`run`, `demo` or `fake-robot` with at least one argument they must refuse."""
    command = draw(st.sampled_from(["run", "demo", "fake-robot"]))
    negative = st.one_of(st.integers(max_value=-1).map(str), st.floats(max_value=-1e-300).map(repr))
    not_a_number = st.one_of(
        st.sampled_from(["nan", "-nan", "inf", "-inf", "1e400", "-1e400", "", "x", "1,5"]),
        argv_text.filter(_not_float),
    )
    not_an_int = st.one_of(
        not_a_number,
        st.floats(allow_nan=False, allow_infinity=False).filter(lambda f: f != int(f)).map(repr),
    )
    good: dict[str, st.SearchStrategy[str]]
    bad: dict[str, st.SearchStrategy[str]]
    if command == "demo":
        good = {"--seed": sane_int(0, 2**64), "--duration": sane(0.1, 60)}
        bad = {
            "--seed": st.one_of(negative.filter(lambda t: "." not in t), not_an_int),
            "--duration": st.one_of(negative, not_a_number, st.just("0"), st.just("1e9")),
        }
    elif command == "fake-robot":
        port = st.one_of(
            st.integers(max_value=-1), st.integers(min_value=65536), st.sampled_from(HUGE_INTS)
        ).map(str)
        speed = st.one_of(negative, not_a_number, st.sampled_from(["0", "-0", "0.0"]))
        good = {
            "--host": st.sampled_from(["127.0.0.1", "localhost", "::1"]),
            "--status-port": sane_int(0, 65535),
            "--modbus-port": sane_int(0, 65535),
            "--speed-mm-s": sane(1, 1e4),
            "--speed-deg-s": sane(1, 1e3),
            "--status-delay-ms": sane(0, 1e3),
            "--ack-delay-ms": sane(0, 1e3),
            "--alarm": argv_text.filter(lambda t: not t.startswith("-")),
            "--fault": st.sampled_from(sorted(cli.FAULT_FLAGS)),
        }
        bad = {
            "--status-port": st.one_of(port, not_an_int),
            "--modbus-port": st.one_of(port, not_an_int),
            "--speed-mm-s": speed,
            "--speed-deg-s": speed,
            "--status-delay-ms": st.one_of(negative, not_a_number),
            "--ack-delay-ms": st.one_of(negative, not_a_number),
            "--fault": argv_text.filter(lambda t: t not in cli.FAULT_FLAGS),
        }
    else:
        good, bad = {}, {}
    argv = [command]
    for name in draw(st.lists(st.sampled_from(sorted(good)), unique=True)) if good else []:
        argv += [name, draw(good[name])]
    how = draw(st.sampled_from(["value"] * 4 + ["unknown", "extra", "bare", "config"]))
    if how == "value" and bad:
        name = draw(st.sampled_from(sorted(bad)))
        value = draw(bad[name])
        argv += [f"{name}={value}"] if draw(st.booleans()) else [name, value]
    elif how == "bare" and bad:
        argv.append(draw(st.sampled_from(sorted(bad))))
    elif how == "extra":
        argv.append(draw(argv_text.filter(lambda t: t and not t.startswith("-"))))
    elif how == "config":
        (files.root / "broken.toml").write_text("[can]\nbogus = 1\n")
        (files.root / "nested.toml").write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
        argv += [
            "--config",
            draw(
                st.sampled_from(
                    [
                        str(files.root / "none.toml"),
                        str(files.root / "broken.toml"),
                        str(files.root / "nested.toml"),
                        str(files.root / "binary"),
                        str(files.root),
                    ]
                )
            ),
        ]
    else:
        argv.insert(draw(st.integers(1, len(argv))), "--no-such-option")
    return argv


def _not_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return not text.startswith("-")
    return False


@envelope(examples=300)
@given(data=st.data())
def test_long_running_commands_refuse_bad_arguments_before_starting(
    files: Files, data: st.DataObject
) -> None:
    (files.root / "binary").write_bytes(bytes(range(256)) * 4)
    argv = data.draw(refused_long_running(files))
    outcome = run_cli(argv)
    assert outcome.status == 2, str(outcome)
    assert_envelope(outcome)


# The commands a token soup may run: not the long-running ones, not evaluate (all its
# methods take seconds), and no option that writes (--out, --report: a junk path would
# be written to).
SOUP_COMMANDS = ("pose", "calibrate", "fit", "predict", "replay", "plan", "methods")
SOUP_OPTIONS = (
    "--height",
    "--translation",
    "--angle",
    "--counts",
    "--span",
    "--sensor",
    "--read",
    "--method",
    "--input",
    "--eta",
    "--model",
    "--budget",
    "--grid",
    "--random",
    "--seed",
    "--max-age",
    "--config",
    "--",
)


def _writes_or_helps(token: str) -> bool:
    """Help exits through SystemExit with a text; --out and --report write files. Also
    their abbreviations, which argparse takes for them."""
    name = token.split("=", 1)[0]
    if token.startswith("-h") or not name.startswith("--") or len(name) < 3:
        return False
    return any(full.startswith(name) for full in ("--help", "--out", "--report"))


@envelope(examples=200)
@given(data=st.data())
def test_any_token_soup(files: Files, data: st.DataObject) -> None:
    """Commands, options of any command, values and junk in any order."""
    token = st.one_of(
        st.sampled_from(SOUP_COMMANDS),
        st.sampled_from(SOUP_OPTIONS),
        any_value,
        st.sampled_from([str(files.teach), str(files.model), str(FIXTURES / "feed_ok.log")]),
    )
    argv = data.draw(st.lists(token, max_size=10))
    assume(not any(_writes_or_helps(t) or t.startswith("-h") for t in argv))
    assume(not argv or argv[0] not in ("run", "demo", "fake-robot", "health"))
    if argv and argv[0] == "plan":
        # Sizes the soup cannot keep small: each pose of a budget is a step of the plan.
        assume(not any(t.startswith(("--b", "--r")) for t in argv))
    outcome = run_cli(argv)
    if argv and argv[0] == "plan":
        assert_plan_envelope(outcome)
    else:
        assert_envelope(outcome)


# --- file contents ---------------------------------------------------------------------------

CELLS = ("nan", "NaN", "inf", "-inf", "1e30", "-1e30", "1e400", "", " ", "x", "1,5", '"1"')
CELLS += ("0x10", "١٢", "1e-400", "-0", "1" * 400, "\x00", '"', "'", "\\", "\ufeff1")
csv_cell = st.one_of(st.sampled_from(CELLS), float_text, int_text, argv_text)


def _scaled(cell: str, factor: float) -> str:
    try:
        return repr(float(cell) * factor)
    except ValueError:
        return cell


@st.composite
def csv_text(draw: st.DrawFn, base: str) -> bytes:
    """A CSV (teaching or query file) after one to three mutations of a valid one."""
    kind = draw(st.sampled_from(["binary", "empty", "edit", "edit", "edit", "edit"]))
    if kind == "binary":
        return draw(st.binary(max_size=400))
    if kind == "empty":
        return draw(st.sampled_from([b"", b"\n", b"\xef\xbb\xbf", b"   \n\n", b"\r\n"]))
    rows = [line.split(",") for line in base.rstrip("\n").split("\n")]
    for _ in range(draw(st.integers(1, 3))):
        what = draw(
            st.sampled_from(
                [
                    "cell",
                    "cell",
                    "column_scale",
                    "drop_column",
                    "header",
                    "fields",
                    "bom",
                    "crlf",
                    "truncate",
                    "few_rows",
                    "same_rows",
                    "junk_line",
                    "duplicate_header",
                    "extra_column",
                ]
            )
        )
        width = len(rows[0])
        if width == 0 and what in ("column_scale", "drop_column", "header"):
            continue
        if what == "cell" and len(rows) > 1:
            i = draw(st.integers(1, len(rows) - 1))
            j = draw(st.integers(0, len(rows[i]) - 1)) if rows[i] else 0
            if rows[i]:
                rows[i][j] = draw(csv_cell)
        elif what == "column_scale":
            j = draw(st.integers(0, width - 1))
            factor = draw(st.sampled_from([1e30, -1.0, 0.0, 1e-30, 1e300, 360.0, 1e5]))
            for row in rows[1:]:
                if j < len(row):
                    row[j] = _scaled(row[j], factor)
        elif what == "drop_column":
            j = draw(st.integers(0, width - 1))
            for row in rows if draw(st.booleans()) else rows[:1]:
                if j < len(row):
                    del row[j]
        elif what == "header":
            rows[0][draw(st.integers(0, width - 1))] = draw(
                st.one_of(st.sampled_from(TEACHING_COLUMNS), argv_text)
            )
        elif what == "fields" and len(rows) > 1:
            row = rows[draw(st.integers(1, len(rows) - 1))]
            if draw(st.booleans()) and row:
                row.pop()
            else:
                row.append(draw(csv_cell))
        elif what == "bom" and rows[0]:  # a header emptied by an earlier mutation has none
            rows[0][0] = "\ufeff" + rows[0][0]
        elif what == "crlf":
            rows = [[*row[:-1], row[-1] + "\r"] if row else row for row in rows]
        elif what == "truncate":
            text = "\n".join(",".join(r) for r in rows)
            cut = draw(st.integers(0, len(text)))
            rows = [line.split(",") for line in text[:cut].split("\n")]
        elif what == "few_rows":
            rows = rows[: draw(st.integers(1, 4))]
        elif what == "same_rows" and len(rows) > 1:
            rows = [rows[0]] + [list(rows[1]) for _ in range(draw(st.integers(1, 40)))]
        elif what == "junk_line":
            rows.insert(draw(st.integers(0, len(rows))), [draw(argv_text)])
        elif what == "duplicate_header":
            rows.insert(draw(st.integers(1, len(rows))), list(rows[0]))
        elif what == "extra_column":
            rows[0].append(draw(st.sampled_from(["label", "taught_at", rows[0][0], ""])))
            for row in rows[1:]:
                row.append(draw(csv_cell))
        if not rows:
            rows = [[""]]
    return ("\n".join(",".join(r) for r in rows) + "\n").encode("utf-8", "surrogatepass")


def _write(path: Path, content: bytes) -> Path:
    path.write_bytes(content)
    return path


def fit_mutated(
    files: Files, data: st.DataObject, text: str, names: tuple[str, str], *options: str
) -> Path | None:
    """`fit` (with `options`) of a teaching file drawn from `text`, both in scratch under
    `names` (teaching, model): within the envelope, and the model if it wrote one."""
    teach = _write(files.scratch / names[0], data.draw(csv_text(text)))
    model = files.scratch / names[1]
    model.unlink(missing_ok=True)
    fitted = run_cli(["fit", str(teach), "--out", str(model), *options])
    assert_envelope(fitted)
    return model if fitted.status == 0 else None


@envelope(examples=250)
@given(data=st.data())
def test_fit_paper_takes_any_teaching_file(files: Files, data: st.DataObject) -> None:
    model = fit_mutated(files, data, files.teach_text, ("teach-fuzz.csv", "fit-paper.json"))
    if model is not None:
        # Whatever fit accepted and wrote, predict can load (or refuse with exit 2).
        assert_envelope(run_cli(["predict", str(model), *INTERIOR]))
        assert_envelope(run_cli(["predict", str(model), "--input", str(files.queries)]))


@envelope(examples=25)
@given(data=st.data())
def test_fit_kinematic_takes_any_teaching_file(files: Files, data: st.DataObject) -> None:
    names = ("teach-fuzz-k.csv", "fit-kinematic.json")
    model = fit_mutated(files, data, files.small_text, names, "--method", "kinematic")
    if model is not None:
        assert_envelope(run_cli(["predict", str(model), "--input", str(files.queries)]))


@envelope(examples=40)
@given(data=st.data())
def test_evaluate_takes_any_teaching_and_heldout_file(files: Files, data: st.DataObject) -> None:
    teach, heldout = files.small, files.teach
    if data.draw(st.booleans()):
        teach = _write(files.scratch / "eval-teach.csv", data.draw(csv_text(files.small_text)))
    else:
        heldout = _write(files.scratch / "eval-held.csv", data.draw(csv_text(files.teach_text)))
    assert_envelope(run_cli(["evaluate", str(teach), str(heldout), "--method", "paper"]))


@envelope(examples=150)
@given(data=st.data())
def test_query_files_for_predict_and_simulate(files: Files, data: st.DataObject) -> None:
    queries = _write(files.scratch / "queries-fuzz.csv", data.draw(csv_text(files.queries_text)))
    if data.draw(st.booleans()):
        argv = ["predict", str(data.draw(st.sampled_from([files.model, files.kinematic])))]
        assert_envelope(run_cli([*argv, "--input", str(queries)]))
    else:
        out = files.scratch / "simulated-fuzz.csv"
        simulated = run_cli(["simulate", str(queries), "--out", str(out), "--seed", "3"])
        assert_envelope(simulated)
        if simulated.status == 0:
            # What simulate wrote is a teaching file fit can read (or refuse).
            assert_envelope(run_cli(["fit", str(out), "--out", str(files.scratch / "s.json")]))


json_value = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(),
        st.sampled_from(HUGE_INTS),
        st.floats(allow_nan=False, allow_infinity=False),
        st.sampled_from([0.0, -0.0, 1e30, -1e30, 1e308, 5e-324]),
        st.text(max_size=8),
    ),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=8,
)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    yield prefix
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _paths(value, (*prefix, i))


def _get(node: Any, path: tuple[Any, ...]) -> Any:
    for key in path:
        node = node[key]
    return node


@st.composite
def model_text(draw: st.DrawFn, docs: list[dict[str, Any]]) -> bytes:
    """A model file: a valid one with a change in structure or numbers, its checksum
    recomputed (so that the checks behind it are reached) or not; or nesting, a
    truncation, bytes that are not UTF-8."""
    doc = json.loads(json.dumps(draw(st.sampled_from(docs))))
    kind = draw(
        st.sampled_from(["replace", "delete", "number", "number", "nest", "truncate", "raw"])
    )
    if kind == "raw":
        return draw(
            st.one_of(
                st.sampled_from(
                    [b"", b"[" * 60000, b"{" * 60000, b'{"a":' * 60000, b"\xff\xfe", b"null"]
                ),
                st.binary(max_size=200),
                json_value.map(lambda v: json.dumps(v).encode()),
            )
        )
    paths = [p for p in _paths(doc) if p and p[-1] != CHECKSUM_KEY]
    if kind == "number":
        paths = [p for p in paths if isinstance(_get(doc, p), int | float)] or paths
    path = draw(st.sampled_from(paths))
    parent, key = _get(doc, path[:-1]), path[-1]
    if kind == "replace":
        parent[key] = draw(json_value)
    elif kind == "delete":
        del parent[key]
    elif kind == "number":
        value = parent[key]
        factor = draw(st.sampled_from([0.0, -1.0, 1e30, 1e-30, 1.0 + 1e-9, 1e300, 3.0]))
        special = draw(st.sampled_from([None, None, None, "nan", "inf", "big"]))
        if special == "nan":
            parent[key] = float("nan")
        elif special == "inf":
            parent[key] = float("inf")
        elif special == "big":
            parent[key] = 10**400
        elif isinstance(value, bool):
            parent[key] = not value
        else:
            parent[key] = value * factor if isinstance(value, float) else int(value * factor)
    elif kind == "nest":
        depth = draw(st.sampled_from([16, 33, 100, 5000]))
        if depth > 100:  # beyond what json (and a checksum over it) can recurse into
            inner = json.dumps(parent[key])
            parent[key] = "@nest@"
            text = json.dumps(doc, indent=1)
            return text.replace('"@nest@"', "[" * depth + inner + "]" * depth).encode()
        for _ in range(depth):
            parent[key] = [parent[key]]
    if draw(st.booleans()):
        with contextlib.suppress(ValueError):
            doc[CHECKSUM_KEY] = content_checksum(doc)
    text = json.dumps(doc, indent=1)
    if kind == "truncate":
        text = text[: draw(st.integers(0, len(text)))]
    return text.encode("utf-8", "surrogatepass")


@envelope(examples=300)
@given(data=st.data())
def test_predict_takes_any_model_file(files: Files, data: st.DataObject) -> None:
    docs = [files.model_doc, files.kinematic_doc]
    model = _write(files.scratch / "model-fuzz.json", data.draw(model_text(docs)))
    how = data.draw(st.sampled_from(["single", "batch", "replay"]))
    if how == "single":
        assert_envelope(run_cli(["predict", str(model), *INTERIOR]))
    elif how == "batch":
        assert_envelope(run_cli(["predict", str(model), "--input", str(files.queries)]))
    else:
        log = str(FIXTURES / "feed_ok.log")
        assert_envelope(run_cli(["replay", log, "--model", str(model)]))


CANDUMP_LINES = (
    "(nan) vcan0 211#0100",
    "(inf) vcan0 211#0100",
    "(-inf) vcan0 211#0100",
    "(1e400) vcan0 191#00000000",
    "(-1.0) vcan0 191#00000000",
    "(1700000001.0) vcan0 FFFFFFFFFF#00",
    "(1700000001.0) vcan0 210#01",
    "(1700000001.0) vcan0 210#0101020304050607",
    "(1700000001.0) vcan0 210#010102030405060708",
    "(1700000001.0) vcan0 210##1" + "00" * 64,
    "(1700000001.0) vcan0 210#R",
    "(1700000001.0) vcan0 210#R9",
    "(1700000001.0) vcan0 210#0",
    "(1700000001.0) vcan0 #00",
    "(1700000001.0) vcan0 210",
    "(1700000001.0)",
    "(1700000001.0) vcan0 191#ZZ",
    "(1700000001.0) vcan0 20000000#00",
    "(1700000001.0) vcan0 1FFFFFFF#00",
)


@st.composite
def can_log(draw: st.DrawFn, logs: dict[str, bytes]) -> tuple[str, bytes]:
    """A log file's suffix and content: garbage, a truncated or damaged real log, or (for
    candump logs) a real one with odd lines."""
    suffix = draw(st.sampled_from([*LOG_SUFFIXES, *logs, ".blf.gz", ".db.gz", ".mf4.gz"]))
    real = logs.get(suffix)
    kind = draw(st.sampled_from(["garbage", "truncate", "flip", "lines"]))
    if real is None or kind == "garbage":
        content = draw(st.one_of(st.binary(max_size=600), st.text(max_size=200).map(str.encode)))
        if real is not None and draw(st.booleans()):
            content = real[: draw(st.integers(0, 200))] + content  # a valid start
        return suffix, content
    if kind == "truncate":
        return suffix, real[: draw(st.integers(0, len(real)))]
    if kind == "flip":
        damaged = bytearray(real)
        for _ in range(draw(st.integers(1, 8))):
            damaged[draw(st.integers(0, len(damaged) - 1))] = draw(st.integers(0, 255))
        return suffix, bytes(damaged)
    if suffix not in (".log", ".log.gz"):
        return suffix, real[: draw(st.integers(0, len(real)))]
    text = (FIXTURES / "feed_ok.log").read_text().splitlines()
    for _ in range(draw(st.integers(1, 4))):
        line = draw(st.one_of(st.sampled_from(CANDUMP_LINES), argv_text))
        text.insert(draw(st.integers(0, len(text))), line)
    content = ("\n".join(text) + "\n").encode()
    return suffix, gzip.compress(content) if suffix.endswith(".gz") else content


@envelope(examples=400)
@given(data=st.data())
def test_replay_takes_any_log_file(files: Files, data: st.DataObject) -> None:
    suffix, content = data.draw(can_log(files.logs))
    log = _write(files.scratch / f"fuzz{suffix}", content)
    argv = ["replay", str(log)]
    if data.draw(st.booleans()):
        argv += ["--model", str(files.model)]
    try:
        assert_envelope(run_cli(argv))
    finally:
        log.unlink()


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(value), repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(value)


TOML_KEYS = (
    ("", "rig_id"),
    ("rig", "feed_point_mm"),
    ("rig", "angle_sign"),
    ("sensors.lift", "coefficient"),
    ("sensors.lift", "factory_coefficient"),
    ("sensors.lift", "zero_count"),
    ("sensors.angle", "min_value"),
    ("working_range", "height_mm"),
    ("sectors", "height_step_mm"),
    ("sectors", "angle_step_deg"),
    ("sectors", "min_points_per_line"),
    ("compensation", "max_correction_mm"),
    ("compensation.paper", "eta1"),
    ("can", "bitrate"),
    ("robot", "workspace_min_mm"),
    ("mqtt", "port"),
    ("paths", "state_dir"),
    ("service", "state_period_ms"),
    ("nowhere", "bogus"),
)
toml_value = st.one_of(
    st.integers(),
    st.sampled_from(HUGE_INTS),
    st.floats(),
    st.sampled_from([0.0, -1.0, 1e-9, 1e20, 1e308, 1e-300]),
    st.text(max_size=8),
    st.booleans(),
    st.lists(st.floats(-1e3, 1e3), max_size=4),
)


@envelope(examples=40)
@given(data=st.data())
def test_config_files(files: Files, data: st.DataObject) -> None:
    """A few mutations only: the configuration's own suite is tests/config/test_config.py."""
    kind = data.draw(st.sampled_from(["key", "key", "key", "nested", "raw"]))
    if kind == "key":
        table, key = data.draw(st.sampled_from(TOML_KEYS))
        line = f"{key} = {_toml_value(data.draw(toml_value))}\n"
        text = (f"[{table}]\n" + line) if table else line
    elif kind == "nested":
        depth = data.draw(st.sampled_from([10, 100, 1000, 50000]))
        text = data.draw(
            st.sampled_from(
                [
                    "a = " + "[" * depth + "]" * depth + "\n",
                    "a = " + "{b = " * depth + "1" + "}" * depth + "\n",
                    "[" + ".".join(["a"] * depth) + "]\n",
                ]
            )
        )
    else:
        text = data.draw(st.text(max_size=100))
    config = files.scratch / "fuzz.toml"
    config.write_text(text, encoding="utf-8", errors="surrogatepass")
    argv = data.draw(
        st.sampled_from(
            [
                ["pose", *INTERIOR, "--config", str(config)],
                ["methods", "--config", str(config)],
                ["predict", str(files.model), *INTERIOR, "--config", str(config)],
            ]
        )
    )
    assert_envelope(run_cli(argv))


@envelope(examples=60)
@given(
    health=st.one_of(
        json_value.map(json.dumps),
        st.builds(
            lambda t, s: json.dumps({"time": t, "state": s}),
            st.one_of(st.floats(), st.sampled_from(HUGE_INTS), st.text(max_size=4)),
            st.one_of(st.sampled_from(["idle", "fault", "stopping"]), json_value),
        ),
        st.sampled_from(["[" * 60000, '{"time": 1e400}', '{"time": -1e400}', "\xff"]),
    )
)
def test_health_takes_any_health_file(files: Files, health: str) -> None:
    """A health file written by a gateway that crashed half-way: unhealthy (1), or bad
    (2), never an internal error."""
    state = files.scratch / "health-state"
    state.mkdir(exist_ok=True)
    (state / "health.json").write_text(health, encoding="utf-8", errors="surrogatepass")
    config = _write(files.scratch / "health.toml", f'[paths]\nstate_dir = "{state}"\n'.encode())
    outcome = run_cli(["health", "--config", str(config)])
    if outcome.status == 1:
        assert outcome.stderr == "", str(outcome)
        assert_json_lines(outcome)
        assert json.loads(outcome.stdout)["healthy"] is False, str(outcome)
        return
    assert_envelope(outcome)
