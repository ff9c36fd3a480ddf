"""Interfaces §2: the command line as a user runs it (the installed `rodfeed` script)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.model_file import content_checksum
from compensation.teaching import format_query_csv, format_teaching_csv
from tests.support.cli import INTERIOR, at, lines, rodfeed
from tests.support.paths import CAN_LOGS
from tests.support.rig import make_teaching, rigid_error


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory, chain: Chain, grid: SectorGrid) -> dict:  # type: ignore[type-arg]
    root = tmp_path_factory.mktemp("cli")
    teach = root / "teach.csv"
    teaching = make_teaching(chain, grid, rigid_error())
    teach.write_text(format_teaching_csv(teaching))
    model = root / "model.json"
    fitted = lines(rodfeed("fit", teach, "--out", model))[0]
    return {"root": root, "teach": teach, "model": model, "fit": fitted}


def test_pose_gives_the_papers_numbers() -> None:
    pose = lines(rodfeed("pose", *at("100.02", "-110.7", "20.04")))[0]
    assert set(pose) == {"x", "y", "z", "a", "b", "c"}
    assert pose["x"] == pytest.approx(-1.445, abs=1e-3)
    assert pose["z"] == pytest.approx(916.25, abs=1e-2)
    assert (pose["a"], pose["b"], pose["c"]) == (0.0, pytest.approx(159.96), -90.0)
    pose = lines(rodfeed("pose", *at("199.82", "439.9", "19.84")))[0]
    assert pose["x"] == pytest.approx(517.44, abs=1e-2)
    assert pose["z"] == pytest.approx(1202.9, abs=0.05)
    negative = lines(rodfeed("pose", *at("0", "0", "-30")))[0]
    assert (negative["a"], negative["b"], negative["c"]) == (-180.0, pytest.approx(150.0), 90.0)


@pytest.mark.parametrize(
    ("counts", "span", "sensor", "read", "k", "factory", "corrected"),
    [
        (("1", "8282"), "400", "lift", "4151", 0.048303345, 202.686, 200.507),
        (("-9100", "9101"), "880", "translation", "2068", 0.048348992, 100.977, 99.986),
        (("0", "1043"), "90", "angle", "116", 0.086289549, 10.195, 10.010),
    ],
)
def test_calibrate_gives_the_papers_numbers(
    counts: tuple[str, str],
    span: str,
    sensor: str,
    read: str,
    k: float,
    factory: float,
    corrected: float,
) -> None:
    out = lines(
        rodfeed(
            "calibrate", "--counts", *counts, "--span", span, "--sensor", sensor, "--read", read
        )
    )[0]
    assert out["k"] == pytest.approx(k, abs=5e-10)
    assert 0.9 < out["factory_error_percent"] < 1.9
    assert out["readings"][0]["factory_value"] == pytest.approx(factory, abs=5e-4)
    assert out["readings"][0]["corrected_value"] == pytest.approx(corrected, abs=5e-4)


def test_fit_reports_and_writes_a_model(files: dict) -> None:  # type: ignore[type-arg]
    assert files["fit"]["lines"] == 95
    assert files["fit"]["rows_used"] == 380
    document = json.loads(files["model"].read_text())
    assert document["format"] == "rodfeed-compensation-model"
    assert document["version"] == 2
    assert document["method"] == "paper"
    assert len(document["provenance"]["sha256"]) == 64
    assert not list(files["root"].glob(".model.json.*"))  # no temporary left behind


def test_predict_interior_query(files: dict) -> None:  # type: ignore[type-arg]
    out = lines(rodfeed("predict", files["model"], *INTERIOR))
    assert len(out) == 1
    line = out[0]
    assert set(line) == {"query", "theoretical", "corrected", "method", "detail"}
    assert line["query"] == {"height_mm": 183.03, "translation_mm": 280.51, "angle_deg": 17.05}
    assert line["method"] == "paper"
    detail = line["detail"]
    assert detail["sector"] == {"height_mm": [100.0, 200.0], "angle_deg": [10.0, 20.0]}
    assert detail["on_line"] is None
    names = [v["name"] for v in detail["vertices"]]
    assert names == ["P1", "P2", "P3", "P4"]
    assert [(v["height_mm"], v["angle_deg"]) for v in detail["vertices"]] == [
        (100.0, 20.0),
        (100.0, 10.0),
        (200.0, 10.0),
        (200.0, 20.0),
    ]
    assert [round(v["distance"], 1) for v in detail["vertices"]] == [84.3, 89.9, 38.5, 22.3]
    assert sum(v["weight"] for v in detail["vertices"]) == pytest.approx(1.0)
    for v in detail["vertices"]:
        assert v["weight"] == pytest.approx(
            0.5 * v["distance_weight"] + 0.5 * v["direction_weight"]
        )
        assert set(v["error"]) == {"x", "y", "z", "a", "b", "c"}
    for axis in "xyz":
        blended = sum(v["weight"] * v["error"][axis] for v in detail["vertices"])
        assert line["corrected"][axis] - line["theoretical"][axis] == pytest.approx(
            blended, abs=1e-6
        )


def test_predict_on_line_and_eta(files: dict) -> None:  # type: ignore[type-arg]
    line = lines(rodfeed("predict", files["model"], *at("200.5", "100", "-29.8")))[0]
    assert line["detail"]["on_line"] == {"height_mm": 200.0, "angle_deg": -30.0}
    assert "vertices" not in line["detail"]
    idw = lines(rodfeed("predict", files["model"], *INTERIOR, "--eta", "1,0"))[0]
    vertices = idw["detail"]["vertices"]
    assert [v["weight"] for v in vertices] == [v["distance_weight"] for v in vertices]


def test_predict_batch_matches_single_and_reports_errors(files: dict, chain: Chain) -> None:  # type: ignore[type-arg]
    queries = np.array(
        [[183.03, 280.51, 17.05], [500.0, 0.0, 0.0], [250.0, -300.0, -45.5], [0.0, 440.0, 90.0]]
    )
    path = files["root"] / "queries.csv"
    path.write_text(format_query_csv(queries))
    batch = lines(rodfeed("predict", files["model"], "--input", path))
    assert len(batch) == 4
    assert batch[1]["error"]["reason"] == 0x82
    assert "outside the working range" in batch[1]["error"]["message"]
    assert "corrected" not in batch[1]
    for i in (0, 2, 3):
        h, tr, t = queries[i]
        single = lines(
            rodfeed("predict", files["model"], *at(repr(float(h)), repr(float(tr)), repr(float(t))))
        )[0]
        assert single == batch[i]


def test_untaught_region_is_refused(files: dict, chain: Chain, grid: SectorGrid) -> None:  # type: ignore[type-arg]
    teach = files["root"] / "partial.csv"
    teaching = make_teaching(chain, grid, rigid_error(), skip={(100.0, 10.0)})
    teach.write_text(format_teaching_csv(teaching))
    model = files["root"] / "partial.json"
    rodfeed("fit", teach, "--out", model)
    single = rodfeed("predict", model, *at("150", "0", "15"), check=False)
    assert single.returncode == 2
    assert single.stdout == ""
    assert len(single.stderr.splitlines()) == 1
    assert "0x84" in single.stderr
    queries = files["root"] / "partial-queries.csv"
    queries.write_text(format_query_csv(np.array([[150.0, 0, 15], [150.0, 0, 45]])))
    batch = lines(rodfeed("predict", model, "--input", queries))
    assert batch[0]["error"]["reason"] == 0x84
    assert "corrected" in batch[1]


def _bad_inputs(files: dict) -> list[tuple[list[str | Path], str]]:  # type: ignore[type-arg]
    root: Path = files["root"]
    (root / "broken.json").write_text('{"format": "rodfeed-compensation-model", "version": 2}')
    (root / "notjson.json").write_text("{")
    (root / "bad.csv").write_text("height_mm,translation_mm\n1,2\n")
    (root / "badrow.csv").write_text(
        "height_mm,translation_mm,angle_deg,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg\n1,2,3,4,5,6,7,8\n"
    )
    (root / "bad.toml").write_text("[can]\nbogus = 1\n")
    (root / "q.csv").write_text("height_mm,translation_mm,angle_deg\n1,2,oops\n")
    other = json.loads(files["model"].read_text())
    other["rig"]["fingerprint"] = "0" * 64
    # Signed again: what is refused here is the other rig, not the edit.
    other["content_sha256"] = content_checksum(other)
    (root / "other.json").write_text(json.dumps(other))
    model = files["model"]
    origin = at("1", "0", "0")
    return [
        (["pose", *at("401", "0", "0")], "working range"),
        (["pose", *at("1", "0", "nan")], "not a finite"),
        (["pose", "--height", "1", "--translation", "0"], "required: --angle"),
        (["pose", "--config", root / "bad.toml", *origin], "can.bogus: unknown key"),
        (["pose", "--config", root / "none.toml", *origin], "cannot read configuration"),
        (["calibrate", "--counts", "5", "5", "--span", "1"], "must differ"),
        (["calibrate", "--counts", "1", "x", "--span", "1"], "not a whole number"),
        (["calibrate", "--counts", "1", "2", "--span", "1", "--sensor", "depth"], "unknown sensor"),
        (["fit", root / "missing.csv", "--out", root / "m.json"], "missing.csv"),
        (["fit", root / "bad.csv", "--out", root / "m.json"], "bad.csv:1: header lacks"),
        (["fit", root / "badrow.csv", "--out", root / "m.json"], "badrow.csv:2: 8 fields"),
        (["fit", files["teach"], "--out", root / "m.json", "--method", "magic"], "unknown method"),
        (["predict", root / "broken.json", *origin], "broken.json: method: Field required"),
        (["predict", root / "notjson.json", *origin], "notjson.json: not JSON"),
        (["predict", root / "other.json", *origin], "other rig geometry"),
        (["predict", model, "--height", "1"], "give --height, --translation and --angle"),
        (["predict", model, "--input", root / "q.csv"], "q.csv:2: column 'angle_deg'"),
        (["predict", model, *origin, "--eta", "0.7,0.7"], "--eta: "),
        (["predict", model, *origin, "--eta", "half"], "--eta: expected E1,E2"),
        (["predict", model, *at("1", "999", "0")], "0x82"),
        (["frobnicate"], "invalid choice"),
        ([], "required: COMMAND"),
    ]


def test_bad_input_exits_2_with_one_line(files: dict) -> None:  # type: ignore[type-arg]
    for args, fragment in _bad_inputs(files):
        result = rodfeed(*args, check=False)
        assert result.returncode == 2, (args, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1, (args, result.stderr)
        assert "Traceback" not in result.stderr
        assert fragment in result.stderr, (args, result.stderr)
        assert result.stdout == ""


def test_unwritable_model_is_a_runtime_failure(files: dict) -> None:  # type: ignore[type-arg]
    result = rodfeed(
        "fit", files["teach"], "--out", files["root"] / "no" / "dir" / "m.json", check=False
    )
    assert result.returncode == 1
    assert len(result.stderr.strip().splitlines()) == 1
    assert "cannot write" in result.stderr


def test_methods_lists_paper() -> None:
    out = lines(rodfeed("methods"))
    assert out[0]["method"] == "paper"
    assert out[0]["default"] is True


# --- regressions: bad input that ended in "internal error" (exit 1) -----------------------------


def assert_bad_input(result: subprocess.CompletedProcess[str], *fragments: str) -> None:
    """Exit 2 and one line on stderr that says what and where (interfaces §2)."""
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert len(result.stderr.splitlines()) == 1, result.stderr
    assert result.stderr.startswith("rodfeed"), result.stderr
    assert "internal error" not in result.stderr
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, (fragment, result.stderr)


def test_nested_json_model_file_is_bad_input(files: dict) -> None:  # type: ignore[type-arg]
    model = files["root"] / "nested.json"
    model.write_text("[" * 60000)
    result = rodfeed("predict", model, *at("1", "0", "0"), check=False)
    assert_bad_input(result, "nested.json")


@pytest.mark.parametrize(
    "text",
    ["a = " + "[" * 60000 + "]" * 60000 + "\n", "a = " + "{b = " * 5000 + "1" + "}" * 5000 + "\n"],
    ids=["arrays", "inline-tables"],
)
def test_nested_toml_config_is_bad_input(files: dict, text: str) -> None:  # type: ignore[type-arg]
    config = files["root"] / "nested.toml"
    config.write_text(text)
    assert_bad_input(rodfeed("methods", "--config", config, check=False), "nested.toml")


@pytest.mark.parametrize(
    ("counts", "span", "fragment"),
    [
        (("1", str(10**400)), "1", "--counts: "),  # OverflowError: int too large for a float
        (("-2147483649", "0"), "1", "--counts: "),
        (("0", "1"), "2.225073858507e-311", "--span: "),  # k subnormal, factory error inf
        (("0", "1"), "1e300", "--span: "),  # k = 1e300: the reading of 2**31 - 1 is inf
    ],
    ids=["count-10**400", "count-beyond-int32", "span-subnormal", "span-1e300"],
)
def test_calibrate_refuses_numbers_that_overflow(
    counts: tuple[str, str], span: str, fragment: str
) -> None:
    result = rodfeed(
        "calibrate",
        "--counts",
        *counts,
        "--span",
        span,
        "--sensor",
        "lift",
        "--read",
        "2147483647",
        check=False,
    )
    assert_bad_input(result, fragment)


def test_calibrate_reads_a_count_with_a_leading_zero_as_decimal() -> None:
    out = lines(rodfeed("calibrate", "--counts", "0001", "8282", "--span", "400"))[0]
    assert out["counts"] == [1, 8282]


FIXTURES = CAN_LOGS


@pytest.fixture(scope="module")
def garbage_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Logs of every format python-can reads that are not logs: garbage, and a real
    candump log cut in the middle of its gzip stream or its BLF container."""
    import can  # noqa: PLC0415

    root = tmp_path_factory.mktemp("garbage-logs")
    garbage = bytes(range(256)) * 8
    for suffix in (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc", ".log.gz"):
        (root / f"garbage{suffix}").write_bytes(garbage)
    messages = list(can.LogReader(str(FIXTURES / "feed_ok.log")))
    for suffix in (".blf", ".log.gz"):
        whole = root / f"whole{suffix}"
        with can.Logger(str(whole)) as logger:
            for message in messages:
                logger.on_message_received(message)
        content = whole.read_bytes()
        (root / f"truncated{suffix}").write_bytes(content[: len(content) // 2])
    blf = (root / "whole.blf").read_bytes()
    # Cut in its file header, and in its first object's header (python-can reads a BLF
    # cut between two objects as a shorter log).
    (root / "truncated-header.blf").write_bytes(blf[:60])
    (root / "truncated-object.blf").write_bytes(blf[:150])
    return root


@pytest.mark.parametrize(
    "name",
    [
        "garbage.blf",  # BLFParseError
        "garbage.db",  # sqlite3.DatabaseError
        "garbage.mf4",  # NotImplementedError: asammdf is not installed
        "garbage.asc",
        "garbage.csv",
        "garbage.log",
        "garbage.trc",
        "garbage.log.gz",
        "truncated-header.blf",  # struct.error
        "truncated-object.blf",
        "truncated.log.gz",  # EOFError
    ],
)
def test_replay_of_a_damaged_log_is_bad_input(garbage_logs: Path, name: str) -> None:
    assert_bad_input(rodfeed("replay", garbage_logs / name, check=False), name)


def test_replay_refuses_a_sqlite_log_whose_data_would_allocate_exabytes(tmp_path: Path) -> None:
    import sqlite3  # noqa: PLC0415

    log = tmp_path / "huge.db"
    with sqlite3.connect(log) as db:
        db.execute("CREATE TABLE messages (ts, id, ext, rem, err, dlc, data)")
        # python-can makes the data with bytearray(2**62): a MemoryError, or worse.
        db.execute("INSERT INTO messages VALUES (1.0, 401, 0, 0, 0, 4, ?)", (2**62,))
    db.close()
    assert_bad_input(rodfeed("replay", log, check=False), "huge.db", "row 1")


@pytest.mark.parametrize(
    ("suffix", "line", "fragment"),
    [
        # The timestamp becomes the line's "time": NaN is no JSON.
        (".log", "(nan) vcan0 210#01010100", "not finite"),
        (".log", "(1700000001.0) vcan0 210#" + "00" * 65, "at most 64"),
        # python-can skips the line with a warning on stderr (exit 0, two streams mixed).
        (".trc", "garbage", "Failed to parse"),
    ],
    ids=["nan-timestamp", "oversized-frame", "trc-unparsable-line"],
)
def test_replay_refuses_a_log_line_that_is_no_frame(
    tmp_path: Path, suffix: str, line: str, fragment: str
) -> None:
    log = tmp_path / f"odd{suffix}"
    head = (FIXTURES / "feed_ok.log").read_text().splitlines()[:3] if suffix == ".log" else []
    log.write_text("\n".join([*head, line]) + "\n")
    result = rodfeed("replay", log, check=False)
    assert_bad_input(result, f"odd{suffix}", fragment)
    assert result.stdout == ""


@pytest.mark.parametrize(
    "args",
    [
        ["fake-robot", "--speed-mm-s", "0"],  # ValueError in FakeRobot: internal error
        ["fake-robot", "--speed-deg-s", "-90"],
        ["fake-robot", "--status-delay-ms", "-1"],  # was accepted: the robot started
        ["fake-robot", "--ack-delay-ms", "-5"],
        ["demo", "--seed", "-1"],  # numpy: expected non-negative integer
        ["demo", "--worked-example", "--seed", "-1"],
        ["demo", "--duration", "0"],  # was accepted: the demo started
        ["demo", "--duration", "1e9"],  # its motion script would fill the memory
        ["plan", "--budget", "3", "--seed", "-1"],
        ["plan", "--random", "3", "--seed", "-1"],
        ["plan", "--random", "2147483647"],  # MemoryError (32 GiB)
        ["health", "--max-age", "-1"],
    ],
    ids=lambda args: "-".join(a.lstrip("-") for a in args),
)
def test_bad_arguments_are_refused_before_anything_starts(args: list[str]) -> None:
    # Before the fix some of these started a server or the demo: a short timeout.
    result = rodfeed(*args, check=False, timeout=20)
    assert_bad_input(result, f"argument {next(a for a in args[::-1] if a.startswith('--'))}: ")
    assert result.stdout == ""


def test_simulate_refuses_queries_the_rig_cannot_reach(files: dict) -> None:  # type: ignore[type-arg]
    queries = files["root"] / "far.csv"
    queries.write_text("height_mm,translation_mm,angle_deg\n100,0,0\n2.5e32,0,0\n")
    result = rodfeed(
        "simulate", queries, "--out", files["root"] / "far-teach.csv", "--seed", "-1", check=False
    )
    assert_bad_input(result, "--seed")
    result = rodfeed("simulate", queries, "--out", files["root"] / "far-teach.csv", check=False)
    assert_bad_input(result, "far.csv:3: column 'height_mm'", "plausible range")


@pytest.mark.parametrize(
    "health",
    [
        '{"time": 1e400, "state": "idle"}',
        f'{{"time": {10**400}}}',
        "[" * 60000,
        '{"time": 1, "state": ["idle"]}',  # found by the envelope: unhashable
        '{"time": 1, "state": {"a": 1}}',
    ],
    ids=["inf", "int-10**400", "nested", "state-list", "state-object"],
)
def test_a_broken_health_file_is_unhealthy_not_an_internal_error(
    tmp_path: Path, health: str
) -> None:
    (tmp_path / "health.json").write_text(health)
    config = tmp_path / "rig.toml"
    config.write_text(f'[paths]\nstate_dir = "{tmp_path}"\n')
    result = rodfeed("health", "--config", config, check=False)
    assert result.returncode == 1, result.stderr
    assert result.stderr == ""
    assert lines(result)[0]["healthy"] is False


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["fit", "dir\nwith newline/teach.csv", "--out", "m.json"], "dir\\nwith newline"),
        (["methods", "--\x85"], "unrecognized arguments"),
        (["methods", "--\u2028"], "unrecognized arguments"),
    ],
    ids=["newline-in-path", "next-line-in-option", "line-separator-in-option"],
)
def test_an_error_is_one_line_whatever_it_quotes(args: list[str], fragment: str) -> None:
    assert_bad_input(rodfeed(*args, check=False), fragment)


def test_a_file_name_that_is_not_utf8_is_printed_as_json(files: dict) -> None:  # type: ignore[type-arg]
    # "\udcff" is how Python hands over the byte 0xff of a file name that is not UTF-8;
    # a strict UTF-8 stdout (a UTF-8 locale) cannot write it: UnicodeEncodeError, an
    # internal error (and in the C locale, a byte that is no UTF-8 in the JSON).
    out = files["root"] / "model-\udcff.json"
    result = rodfeed("fit", files["teach"], "--out", out, env={"PYTHONIOENCODING": "utf-8:strict"})
    assert lines(result)[0]["model"] == str(out)
    assert out.exists()


def test_fit_never_overwrites_its_input(files: dict, tmp_path: Path) -> None:  # type: ignore[type-arg]
    teach = tmp_path / "teach.csv"
    teach.write_bytes(files["teach"].read_bytes())
    link = tmp_path / "link.csv"
    link.symlink_to(teach)
    before = teach.read_bytes()
    for out in (teach, tmp_path / "." / "teach.csv", link):
        assert_bad_input(
            rodfeed("fit", teach, "--out", out, check=False), "is the teaching file itself"
        )
    assert teach.read_bytes() == before


def test_a_report_that_cannot_be_written_is_a_runtime_failure(files: dict) -> None:  # type: ignore[type-arg]
    occupied = files["root"] / "occupied"
    occupied.write_text("a file, not a directory")
    result = rodfeed(
        "evaluate",
        files["teach"],
        files["teach"],
        "--method",
        "paper",
        "--report",
        occupied,
        check=False,
    )
    assert result.returncode == 1, result.stderr  # FileExistsError was an internal error
    assert len(result.stderr.splitlines()) == 1, result.stderr
    assert "cannot write" in result.stderr


# --- the entry point: interrupts, a closed pipe, and our own bugs -------------------------------


def _raising(exc: BaseException) -> object:
    def run(config: object, args: object) -> int:
        raise exc

    return run


def test_an_interrupt_exits_130(monkeypatch: pytest.MonkeyPatch) -> None:
    from gateway.cli import main as cli  # noqa: PLC0415

    monkeypatch.setattr(cli, "_cmd_methods", _raising(KeyboardInterrupt()))
    assert cli.main(["methods"]) == 130


def test_a_closed_pipe_exits_0(monkeypatch: pytest.MonkeyPatch) -> None:
    import io  # noqa: PLC0415

    from gateway.cli import main as cli  # noqa: PLC0415

    stderr = io.StringIO()
    monkeypatch.setattr(sys, "stderr", stderr)
    monkeypatch.setattr(cli, "_cmd_methods", _raising(BrokenPipeError()))
    assert cli.main(["methods"]) == 0
    assert stderr.closed  # nothing more to say to a reader that went away


def test_a_bug_is_an_internal_error_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from gateway.cli import main as cli  # noqa: PLC0415

    monkeypatch.delenv("RODFEED_DEBUG", raising=False)
    monkeypatch.setattr(cli, "_cmd_methods", _raising(ZeroDivisionError("a bug\nof ours")))
    assert cli.main(["methods"]) == 1
    err = capsys.readouterr().err
    assert err.splitlines() == [
        "rodfeed: internal error: ZeroDivisionError: a bug\\nof ours "
        "(set RODFEED_DEBUG=1 for the traceback)"
    ]
    monkeypatch.setenv("RODFEED_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        cli.main(["methods"])


def test_a_lone_double_dash_as_an_option_value_is_refused() -> None:
    # Python 3.11's argparse hands `--angle=--` to the command as an empty list.
    result = rodfeed("pose", "--height", "0", "--translation", "0", "--angle=--", check=False)
    assert result.returncode == 2
    assert "--angle: expected one argument" in result.stderr
    assert "internal error" not in result.stderr
