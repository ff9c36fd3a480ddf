"""A taught pose far from its theoretical pose is not a pose of this rig: the robot was
somewhere else, or a sensor reads wrong. `[teaching] max_deviation_mm`/`_deg` refuse it
live (`teach`) and in `rodfeed fit` (each row named), unless `fit --allow-far`."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from compensation.evaluation import point_errors
from compensation.kinematics import Chain
from compensation.teaching import parse_teaching_csv
from config import ConfigError, RodfeedConfig, load_config
from gateway.errors import CommandError
from tests.support.cli import lines, rodfeed
from tests.support.gateway_harness import running_system, wait_for
from tests.support.paths import PAPER_TABLE4

# The paper's 16 taught poses (Table 4), as ../shared/data has them.
PAPER_DATA = PAPER_TABLE4


@pytest.mark.timeout(30)
async def test_a_live_teach_690_mm_off_is_refused_and_nothing_is_appended(tmp_path: Path) -> None:
    async with running_system(tmp_path, model=None) as system:
        robot = system.robot
        robot.pose = dataclasses.replace(robot.pose, x_mm=robot.pose.x_mm + 690.0)
        status = system.gateway.links.status
        await wait_for(
            lambda: (
                status.latest is not None and abs(status.latest.pose.x_mm - robot.pose.x_mm) < 0.01
            ),
            3.0,
            "the moved pose reported",
        )
        with pytest.raises(CommandError, match=r"6[89]\d\.\d mm from the theoretical pose"):
            await system.gateway.teach("far")
        refused = system.events_of("teach-refused")
        assert len(refused) == 1
        assert refused[0]["label"] == "far"
        assert "max_deviation_mm (100)" in refused[0]["reason"]
        assert not system.events_of("taught")
        # A turn beyond the degrees' limit is refused as well.
        robot.pose = dataclasses.replace(
            robot.pose, x_mm=robot.pose.x_mm - 690.0, b_deg=robot.pose.b_deg - 12.0
        )
        await wait_for(
            lambda: (
                status.latest is not None
                and abs(status.latest.pose.b_deg - robot.pose.b_deg) < 0.01
            ),
            3.0,
            "the turned pose reported",
        )
        with pytest.raises(CommandError, match="max_deviation_deg"):
            await system.gateway.teach("turned")
        # Back at the rod: taught.
        robot.pose = dataclasses.replace(robot.pose, b_deg=robot.pose.b_deg + 12.0)
        await wait_for(
            lambda: (
                status.latest is not None
                and abs(status.latest.pose.b_deg - robot.pose.b_deg) < 0.01
            ),
            3.0,
            "the pose back",
        )
        assert (await system.gateway.teach("near"))["already_taught"] is False
    teaching = parse_teaching_csv((tmp_path / "state" / "teach.csv").read_text())
    assert [row[0] for row in teaching.extra_values] == ["near"]


def far_teaching(tmp_path: Path, text: str) -> Path:
    """The paper's rows, then two the robot taught elsewhere (690 mm off, 15° turned)."""
    rows = text.rstrip("\n").splitlines()
    header, first = rows[0], rows[1].split(",")
    x = first.copy()
    x[3] = str(float(x[3]) + 690.0)
    b = first.copy()
    b[7] = str(float(b[7]) - 15.0)
    path = tmp_path / "teach.csv"
    path.write_text("\n".join([header, *rows[1:], ",".join(x), ",".join(b)]) + "\n")
    return path


def test_fit_refuses_far_rows_naming_each(tmp_path: Path) -> None:
    teach = far_teaching(tmp_path, PAPER_DATA.read_text())
    out = tmp_path / "model.json"
    result = rodfeed("fit", teach, "--out", out, check=False)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1
    assert "2 taught pose(s) too far" in result.stderr
    assert f"{teach}:18: the taught pose is 69" in result.stderr  # 690 mm and the row's own
    assert f"{teach}:19: the taught pose is turned" in result.stderr
    assert "--allow-far" in result.stderr
    assert not out.exists()
    fitted = lines(rodfeed("fit", teach, "--out", out, "--allow-far"))[0]
    assert fitted["rows"] == 18


def test_the_papers_poses_pass_by_default(tmp_path: Path, config: RodfeedConfig) -> None:
    from compensation.limits import too_far  # noqa: PLC0415

    teaching = parse_teaching_csv(PAPER_DATA.read_text())
    theoretical = Chain.from_config(config.rig).poses(*teaching.sensors.T)
    assert too_far(theoretical, teaching.poses, config.teaching) == [None] * 16
    mm, deg = point_errors(teaching.poses, theoretical)
    # The figures default.toml quotes; row 11 of the paper (file line 12) is the worst.
    assert float(mm.max()) == pytest.approx(20.37, abs=0.01)
    assert int(np.argmax(mm)) + 2 == 12
    assert float(deg.max()) == pytest.approx(2.14, abs=0.01)
    fitted = lines(rodfeed("fit", PAPER_DATA, "--out", tmp_path / "m.json"))[0]
    assert fitted["rows"] == 16


def test_a_tighter_limit_refuses_the_papers_worst_row(tmp_path: Path) -> None:
    config = tmp_path / "rodfeed.toml"
    config.write_text("[teaching]\nmax_deviation_mm = 20.0\n")
    result = rodfeed(
        "fit", PAPER_DATA, "--out", tmp_path / "m.json", "--config", config, check=False
    )
    assert result.returncode == 2
    assert "1 taught pose(s) too far" in result.stderr
    assert f"{PAPER_DATA}:12: the taught pose is 20.4 mm" in result.stderr


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "1e9"])
def test_the_limits_are_checked(tmp_path: Path, value: str) -> None:
    path = tmp_path / "rodfeed.toml"
    path.write_text(f"[teaching]\nmax_deviation_mm = {value}\n")
    with pytest.raises(ConfigError, match=r"teaching\.max_deviation_mm"):
        load_config(path, environ={})
