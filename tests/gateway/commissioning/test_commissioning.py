"""Commissioning from the command line: plan, simulate, fit the better methods, predict with
validity, evaluate with a report, and the gateway on a fitted model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from compensation.teaching import parse_query_csv, parse_teaching_csv
from config import RodfeedConfig
from drivers.can.plc_frames import PlcCommand
from tests.support.cli import lines, rodfeed
from tests.support.gateway_harness import running_system
from tests.support.paths import CAN_LOGS
from tests.support.rig import paper_sector_csv


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("commissioning")
    paths = {
        name: root / f"{name}.csv"
        for name in ("plan", "grid", "held", "teach", "teachgrid", "heldout")
    }
    rodfeed("plan", "--budget", "48", "--out", paths["plan"])
    rodfeed("plan", "--grid", "--out", paths["grid"])
    rodfeed("plan", "--random", "300", "--seed", "5", "--out", paths["held"])
    rodfeed("simulate", paths["plan"], "--out", paths["teach"], "--structure", "compliant")
    rodfeed("simulate", paths["grid"], "--out", paths["teachgrid"], "--structure", "compliant")
    rodfeed(
        "simulate", paths["held"], "--exact", "--out", paths["heldout"], "--structure", "compliant"
    )
    model = root / "auto.json"
    paths["fit"] = root / "fit.json"
    paths["fit"].write_text(
        rodfeed("fit", paths["teach"], "--out", model, "--method", "auto").stdout
    )
    paths["model"] = model
    paths["root"] = root
    return paths


def test_plans_stay_inside_the_working_range(sets: dict[str, Path], config: RodfeedConfig) -> None:
    w = config.working_range
    for name, size in (("plan", 48), ("grid", 380), ("held", 300)):
        q = parse_query_csv(sets[name].read_text()).sensors
        assert len(q) == size
        assert np.all(q[:, 0] >= w.height_mm.min)
        assert np.all(q[:, 0] <= w.height_mm.max)
        assert np.all(np.abs(q[:, 1]) <= 440.0)
        assert np.all(np.abs(q[:, 2]) <= 90.0)
    again = rodfeed("plan", "--budget", "48").stdout
    assert again == sets["plan"].read_text()  # deterministic for a seed


def test_simulated_teaching_is_noisy_and_heldout_exact(sets: dict[str, Path]) -> None:
    teach = parse_teaching_csv(sets["teach"].read_text())
    plan = parse_query_csv(sets["plan"].read_text()).sensors
    assert len(teach) == 48
    # Read values differ from the true positions by the encoders' small errors only.
    assert np.abs(teach.sensors - plan).max() < 0.5
    held_a = parse_teaching_csv(sets["heldout"].read_text())
    rodfeed(
        "simulate",
        sets["held"],
        "--exact",
        "--out",
        sets["root"] / "again.csv",
        "--structure",
        "compliant",
    )
    held_b = parse_teaching_csv((sets["root"] / "again.csv").read_text())
    np.testing.assert_array_equal(held_a.poses, held_b.poses)


def test_auto_says_what_it_picked(sets: dict[str, Path]) -> None:
    summary = json.loads(sets["fit"].read_text())
    assert summary["requested_method"] == "auto"
    assert summary["method"] in ("kinematic", "kinematic+gp")
    assert summary["choice"]["picked"] == summary["method"]
    assert "reason" in json.dumps(summary["choice"])
    assert summary["identification"]


def test_predict_with_a_fitted_model(sets: dict[str, Path]) -> None:
    line = lines(
        rodfeed(
            "predict", sets["model"], "--height", "183", "--translation", "280", "--angle", "17"
        )
    )[0]
    assert line["method"] in ("kinematic", "kinematic+gp")
    detail = line["detail"]
    assert detail["support_distance"] >= 0
    assert detail["max_support_distance"] == 5.0
    assert set(line["corrected"]) == set("xyzabc")


def test_validity_refuses_far_outside_the_taught_support(
    sets: dict[str, Path], tmp_path: Path
) -> None:
    corner = tmp_path / "corner.csv"
    corner.write_text(
        "height_mm,translation_mm,angle_deg\n"
        + "".join(
            f"{h},{tr},{t}\n"
            for h in (0, 40, 80)
            for tr in (-440, -300, -160)
            for t in (-90, -80, -70)
        )
    )
    teach = tmp_path / "corner-teach.csv"
    rodfeed("simulate", corner, "--out", teach)
    model = tmp_path / "corner.json"
    rodfeed("fit", teach, "--out", model, "--method", "kinematic")
    near = lines(
        rodfeed("predict", model, "--height", "40", "--translation", "-300", "--angle", "-80")
    )[0]
    assert "corrected" in near
    far = rodfeed(
        "predict", model, "--height", "390", "--translation", "400", "--angle", "85", check=False
    )
    assert far.returncode == 2
    assert "0x84" in far.stderr
    assert "grid steps" in far.stderr
    queries = tmp_path / "q.csv"
    queries.write_text("height_mm,translation_mm,angle_deg\n40,-300,-80\n390,400,85\n")
    batch = lines(rodfeed("predict", model, "--input", queries))
    assert "corrected" in batch[0]
    assert batch[1]["error"]["reason"] == 0x84
    strict = tmp_path / "strict.toml"
    strict.write_text("[compensation]\nmax_support_distance = 0.01\n")
    refused = rodfeed(
        "predict",
        model,
        "--config",
        strict,
        "--height",
        "41",
        "--translation",
        "-300",
        "--angle",
        "-80",
        check=False,
    )
    assert refused.returncode == 2


def test_evaluate_prints_one_line_per_method_and_writes_a_report(sets: dict[str, Path]) -> None:
    report = sets["root"] / "report"
    result = rodfeed(
        "evaluate",
        sets["teachgrid"],
        sets["heldout"],
        "--method",
        "paper",
        "--method",
        "auto",
        "--report",
        report,
    )
    out = {line["method"]: line for line in lines(result)}
    assert set(out) == {"theoretical", "paper", "auto"}
    for name in ("paper", "auto"):
        position, orientation = out[name]["position_mm"], out[name]["orientation_deg"]
        assert set(position) >= {"rms", "p95", "max", "axis"}
        assert set(position["axis"]) == {"x", "y", "z"}
        assert set(orientation) == {"rms", "max"}
        assert position["rms"] < out["theoretical"]["position_mm"]["rms"] / 10
    # On the paper's own full grid the better method is no worse than the paper's.
    assert out["auto"]["position_mm"]["rms"] <= out["paper"]["position_mm"]["rms"]
    assert out["auto"]["orientation_deg"]["rms"] <= out["paper"]["orientation_deg"]["rms"]
    page = (report / "report.md").read_text()
    assert "| auto |" in page
    pngs = sorted(p.name for p in report.glob("*.png"))
    assert "error-vs-distance.png" in pngs
    assert any(name.startswith("map-paper") for name in pngs)
    for png in report.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_reports_a_method_that_cannot_fit(sets: dict[str, Path]) -> None:
    out = {
        line["method"]: line
        for line in lines(rodfeed("evaluate", sets["teach"], sets["heldout"], "--method", "paper"))
    }
    # 48 planned poses are not grid lines: the paper's method has (almost) nothing to use.
    paper = out["paper"]
    # ("count" is what it answered; the rest it refused with 0x84.)
    assert "error" in paper or paper["refused"] > paper["count"]


def test_methods_lists_all_with_auto() -> None:
    names = [line["method"] for line in lines(rodfeed("methods"))]
    assert names == ["paper", "kinematic", "kinematic+gp", "kinematic+local", "auto"]


def test_bad_commissioning_input_exits_2(sets: dict[str, Path]) -> None:
    for args, fragment in (
        (["plan"], "--budget"),
        (["plan", "--budget", "0"], "budget"),
        (["evaluate", sets["teach"], sets["heldout"], "--method", "magic"], "unknown method"),
        (["simulate", sets["root"] / "nope.csv", "--out", sets["root"] / "x.csv"], "nope.csv"),
    ):
        result = rodfeed(*args, check=False)
        assert result.returncode == 2, (args, result.stderr)
        assert fragment in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1


async def test_replay_and_the_gateway_use_a_fitted_model(
    sets: dict[str, Path], tmp_path: Path
) -> None:
    replayed = lines(rodfeed("replay", CAN_LOGS / "feed_ok.log", "--model", sets["model"]))
    assert all(line["outcome"] == "target" for line in replayed)
    assert {line["method"] for line in replayed} <= {"kinematic", "kinematic+gp"}

    async with running_system(tmp_path, model=sets["model"]) as system:
        assert await system.feed(PlcCommand.FEED) == [0x00, 0x01, 0x02]
        assert system.gateway.model_info is not None
        assert system.gateway.model_info["method"] in ("kinematic", "kinematic+gp")


def test_the_report_shows_that_refused_poses_are_the_ones_with_large_errors(
    sets: dict[str, Path],
) -> None:
    # The paper's layout: one sector, 16 poses; held-out over the whole range. Away from
    # the sector the identification extrapolates: its std refuses near it, the support
    # distance farther out, and both where the error would have been large.
    root = sets["root"]
    sector = root / "sector.csv"
    sector.write_text(paper_sector_csv())
    taught = root / "sector-taught.csv"
    rodfeed("simulate", sector, "--out", taught, "--structure", "compliant")
    report = root / "sector-report"
    rodfeed("evaluate", taught, sets["heldout"], "--method", "kinematic", "--report", report)
    page = (report / "report.md").read_text()
    assert "## Where the models refuse" in page
    section = page.split("## Where the models refuse")[1]
    row = next(line for line in section.splitlines() if line.startswith("| kinematic | "))
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    groups = [cell.split(", ") for cell in cells[1:]]
    (answered, answered_rms), (far, far_rms), (unsure, unsure_rms) = groups
    assert int(answered) + int(far) + int(unsure) == 300
    assert int(far) > 0
    assert int(unsure) > 0
    assert int(answered) > 0
    assert float(answered_rms) < 1.0
    assert float(unsure_rms) > 1.5 * float(answered_rms)
    assert float(far_rms) > 2 * float(unsure_rms)
    assert (report / "refusals.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # `fit` says how little of the range such a model answers; a 48-pose plan, all of it.
    fitted = lines(rodfeed("fit", taught, "--out", root / "sector.json", "--method", "kinematic"))
    assert 0 < fitted[0]["answers_of_working_range"] < 0.3
    assert json.loads(sets["fit"].read_text())["answers_of_working_range"] >= 0.98
