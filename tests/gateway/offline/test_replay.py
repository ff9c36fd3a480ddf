"""`rodfeed replay` on the committed logs of the simulated rig (tests/fixtures/can)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from compensation.kinematics import Chain
from config import RodfeedConfig
from tests.support.cli import lines, rodfeed
from tests.support.paths import CAN_LOGS

FIXTURES = CAN_LOGS
SCENARIOS = ["feed_ok", "stale_sensor", "preop_drop", "out_of_range", "malformed", "retransmission"]


def expected(name: str) -> list[dict]:  # type: ignore[type-arg]
    return json.loads((FIXTURES / f"{name}.truth.json").read_text())["requests"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_each_request_gets_the_expected_outcome(name: str, model: Path) -> None:
    got = lines(rodfeed("replay", FIXTURES / f"{name}.log", "--model", model))
    want = expected(name)
    assert len(got) == len(want)
    for line, truth in zip(got, want, strict=True):
        assert line["time"] == pytest.approx(truth["timestamp_s"], abs=1e-6)
        assert (line["command"], line["sequence"], line["rod"]) == (
            truth["command"],
            truth["sequence"],
            truth["rod_index"],
        )
        assert line["retransmission"] is truth["retransmission"]
        # What the gateway holds is the last PDO received (older than the truth if stale).
        assert line["sensors"]["counts"] == {k: v["count"] for k, v in truth["last_pdo"].items()}
        code = int(truth["expected_outcome"], 16)
        if code == 0:
            assert line["outcome"] == "target", line
            assert line["method"] == "paper"
            assert set(line["target"]) == set("xyzabc")
        else:
            assert line["outcome"] == "refused", line
            assert line["reason"] == code
            assert line["message"]


def test_a_retransmission_repeats_the_first_outcome(model: Path) -> None:
    got = lines(rodfeed("replay", FIXTURES / "retransmission.log", "--model", model))
    first, again = got[0], got[1]
    assert again["retransmission"] is True
    assert first["sequence"] == again["sequence"]
    for key in ("outcome", "target", "theoretical", "sensors"):
        assert again[key] == first[key]


def test_targets_equal_predict_for_the_same_sensors(model: Path) -> None:
    for line in lines(rodfeed("replay", FIXTURES / "feed_ok.log", "--model", model)):
        s = line["sensors"]
        predicted = lines(
            rodfeed(
                "predict",
                model,
                "--height",
                repr(s["height_mm"]),
                "--translation",
                repr(s["translation_mm"]),
                "--angle",
                repr(s["angle_deg"]),
            )
        )[0]
        for axis in "xyzabc":
            assert line["target"][axis] == pytest.approx(predicted["corrected"][axis], abs=1e-6)
            assert line["theoretical"][axis] == pytest.approx(
                predicted["theoretical"][axis], abs=1e-6
            )


def test_corrected_sensor_values_use_the_configured_coefficients(config: RodfeedConfig) -> None:
    line = lines(rodfeed("replay", FIXTURES / "feed_ok.log"))[0]
    counts = line["sensors"]["counts"]
    assert line["sensors"]["height_mm"] == pytest.approx(
        config.sensors.lift.coefficient * counts["lift"], abs=1e-9
    )
    assert line["sensors"]["angle_deg"] == pytest.approx(
        config.sensors.angle.coefficient * counts["angle"], abs=1e-9
    )


def test_without_a_model_targets_are_theoretical(chain: Chain) -> None:
    for line in lines(rodfeed("replay", FIXTURES / "feed_ok.log")):
        assert line["outcome"] == "target"
        assert line["method"] is None
        assert line["target"] == line["theoretical"]
        s = line["sensors"]
        pose = chain.poses(s["height_mm"], s["translation_mm"], s["angle_deg"])
        np.testing.assert_allclose([line["target"][k] for k in "xyz"], pose[:3], atol=1e-6)


def test_bad_logs_exit_2_with_one_line(tmp_path: Path) -> None:
    broken = tmp_path / "broken.log"
    broken.write_text("(1700000000.000001) vcan0 191#0A000000 R\nthis is not candump\n")
    cases = [
        (tmp_path / "missing.log", "no such log file"),
        (tmp_path / "notes.txt", "not a CAN log"),
        (broken, "unreadable CAN log"),
    ]
    (tmp_path / "notes.txt").write_text("hello")
    for path, fragment in cases:
        result = rodfeed("replay", path, check=False)
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
        assert fragment in result.stderr


# Frames no reading of the layout accepts: a 2-byte TPDO1 of the lift node, a heartbeat
# with no such NMT state, a 1-byte PLC request (the shipped layout's ids).
MALFORMED_FRAMES = ["191#0102", "713#42", "210#01"]


@pytest.mark.parametrize("count", [0, 1, 7])
def test_malformed_frames_are_counted_and_named(tmp_path: Path, model: Path, count: int) -> None:
    # Field report: `rodfeed replay` skipped malformed frames without a word. Now every
    # one is counted (stderr, and the --summary line), the first named, nothing else lost.
    good = (FIXTURES / "feed_ok.log").read_text().splitlines()
    bad = [
        f"(1700000000.{50_000 + i:06d}) vcan0 {MALFORMED_FRAMES[i % len(MALFORMED_FRAMES)]}"
        for i in range(count)
    ]
    log = tmp_path / "mixed.log"
    log.write_text("\n".join(sorted(good + bad, key=lambda line: line.split(")")[0])) + "\n")
    result = rodfeed("replay", log, "--model", model, "--summary")
    *requests, last = lines(result)
    summary = last["summary"]
    assert summary["malformed"] == count
    assert len(summary["malformed_reasons"]) == count
    assert summary["frames"] == len(good) + count
    assert len(requests) == summary["requests"] == len(expected("feed_ok"))
    assert all(r["outcome"] == "target" for r in requests)
    said = result.stderr.strip()
    assert said.startswith(f"rodfeed replay: {len(good) + count} frames, {count} malformed")
    assert ("first: " in said) is (count > 0)
