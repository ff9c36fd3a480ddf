"""Interfaces §2: the command line as a user runs it (the installed `rodfeed` script)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.teaching import format_query_csv, format_teaching_csv
from tests.conftest import make_teaching, rigid_error

RODFEED = shutil.which("rodfeed", path=str(Path(sys.executable).parent)) or "rodfeed"


def rodfeed(*args: str | Path, check: bool = True) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    result = subprocess.run(
        [RODFEED, *map(str, args)], capture_output=True, text=True, timeout=60, env=env, check=False
    )
    if check:
        assert result.returncode == 0, result.stderr
    return result


def lines(result: subprocess.CompletedProcess[str]) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(line) for line in result.stdout.splitlines()]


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
    pose = lines(
        rodfeed("pose", "--height", "100.02", "--translation", "-110.7", "--angle", "20.04")
    )[0]
    assert set(pose) == {"x", "y", "z", "a", "b", "c"}
    assert pose["x"] == pytest.approx(-1.445, abs=1e-3)
    assert pose["z"] == pytest.approx(916.25, abs=1e-2)
    assert (pose["a"], pose["b"], pose["c"]) == (0.0, pytest.approx(159.96), -90.0)
    pose = lines(
        rodfeed("pose", "--height", "199.82", "--translation", "439.9", "--angle", "19.84")
    )[0]
    assert pose["x"] == pytest.approx(517.44, abs=1e-2)
    assert pose["z"] == pytest.approx(1202.9, abs=0.05)
    negative = lines(rodfeed("pose", "--height", "0", "--translation", "0", "--angle", "-30"))[0]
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
    out = lines(
        rodfeed(
            "predict",
            files["model"],
            "--height",
            "183.03",
            "--translation",
            "280.51",
            "--angle",
            "17.05",
        )
    )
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
    line = lines(
        rodfeed(
            "predict",
            files["model"],
            "--height",
            "200.5",
            "--translation",
            "100",
            "--angle",
            "-29.8",
        )
    )[0]
    assert line["detail"]["on_line"] == {"height_mm": 200.0, "angle_deg": -30.0}
    assert "vertices" not in line["detail"]
    idw = lines(
        rodfeed(
            "predict",
            files["model"],
            "--height",
            "183.03",
            "--translation",
            "280.51",
            "--angle",
            "17.05",
            "--eta",
            "1,0",
        )
    )[0]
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
            rodfeed(
                "predict",
                files["model"],
                "--height",
                repr(float(h)),
                "--translation",
                repr(float(tr)),
                "--angle",
                repr(float(t)),
            )
        )[0]
        assert single == batch[i]


def test_untaught_region_is_refused(files: dict, chain: Chain, grid: SectorGrid) -> None:  # type: ignore[type-arg]
    teach = files["root"] / "partial.csv"
    teaching = make_teaching(chain, grid, rigid_error(), skip={(100.0, 10.0)})
    teach.write_text(format_teaching_csv(teaching))
    model = files["root"] / "partial.json"
    rodfeed("fit", teach, "--out", model)
    single = rodfeed(
        "predict", model, "--height", "150", "--translation", "0", "--angle", "15", check=False
    )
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
    (root / "other.json").write_text(json.dumps(other))
    model = files["model"]
    return [
        (["pose", "--height", "401", "--translation", "0", "--angle", "0"], "working range"),
        (["pose", "--height", "1", "--translation", "0", "--angle", "nan"], "not a finite"),
        (["pose", "--height", "1", "--translation", "0"], "required: --angle"),
        (
            [
                "pose",
                "--config",
                root / "bad.toml",
                "--height",
                "1",
                "--translation",
                "0",
                "--angle",
                "0",
            ],
            "can.bogus: unknown key",
        ),
        (
            [
                "pose",
                "--config",
                root / "none.toml",
                "--height",
                "1",
                "--translation",
                "0",
                "--angle",
                "0",
            ],
            "cannot read configuration",
        ),
        (["calibrate", "--counts", "5", "5", "--span", "1"], "must differ"),
        (["calibrate", "--counts", "1", "x", "--span", "1"], "not a whole number"),
        (["calibrate", "--counts", "1", "2", "--span", "1", "--sensor", "depth"], "unknown sensor"),
        (["fit", root / "missing.csv", "--out", root / "m.json"], "missing.csv"),
        (["fit", root / "bad.csv", "--out", root / "m.json"], "bad.csv:1: header lacks"),
        (["fit", root / "badrow.csv", "--out", root / "m.json"], "badrow.csv:2: 8 fields"),
        (["fit", files["teach"], "--out", root / "m.json", "--method", "magic"], "unknown method"),
        (
            [
                "predict",
                root / "broken.json",
                "--height",
                "1",
                "--translation",
                "0",
                "--angle",
                "0",
            ],
            "broken.json: method: Field required",
        ),
        (
            [
                "predict",
                root / "notjson.json",
                "--height",
                "1",
                "--translation",
                "0",
                "--angle",
                "0",
            ],
            "notjson.json: not JSON",
        ),
        (
            ["predict", root / "other.json", "--height", "1", "--translation", "0", "--angle", "0"],
            "other rig geometry",
        ),
        (["predict", model, "--height", "1"], "give --height, --translation and --angle"),
        (["predict", model, "--input", root / "q.csv"], "q.csv:2: column 'angle_deg'"),
        (
            [
                "predict",
                model,
                "--height",
                "1",
                "--translation",
                "0",
                "--angle",
                "0",
                "--eta",
                "0.7,0.7",
            ],
            "--eta: ",
        ),
        (
            [
                "predict",
                model,
                "--height",
                "1",
                "--translation",
                "0",
                "--angle",
                "0",
                "--eta",
                "half",
            ],
            "--eta: expected E1,E2",
        ),
        (["predict", model, "--height", "1", "--translation", "999", "--angle", "0"], "0x82"),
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


def test_demo_runs_the_worked_example() -> None:
    result = rodfeed("demo", "--worked-example", "--non-interactive", "--seed", "3")
    assert "200.507" in result.stdout  # the corrected lift reading of method §2
    assert "916.250" in result.stdout  # the theoretical z of Table 4
    rows = {
        line.split("│")[1].strip(): line
        for line in result.stdout.splitlines()
        if line.count("│") > 3
    }
    theoretical = float(rows["theoretical"].split("│")[2])
    compensated = float(rows["compensated"].split("│")[2])
    assert compensated < theoretical / 5


def test_demo_runs_the_whole_system() -> None:
    result = rodfeed("demo", "--non-interactive", "--duration", "10", "--seed", "2")
    summary = json.loads(result.stdout.strip().splitlines()[-1])["summary"]
    assert summary["requests"] >= 2
    assert summary["placed"] == summary["requests"]
    theoretical, compensated = summary["theoretical_targets"], summary["compensated_targets"]
    assert compensated["rms_mm"] < theoretical["rms_mm"] / 5
    assert compensated["success_rate"] == 1.0
    assert theoretical["success_rate"] == 0.0
