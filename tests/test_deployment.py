"""What can be checked of the deployment here: the wheel, the unit file, the Dockerfile."""

from __future__ import annotations

import configparser
import re
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_carries_every_package_and_the_shipped_config(tmp_path: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        timeout=300,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("rodfeed-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "config/default.toml" in names
    for package in (
        "compensation",
        "config",
        "drivers",
        "drivers/can",
        "drivers/efort",
        "drivers/sim",
        "gateway",
    ):
        assert f"{package}/__init__.py" in names, package
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "rodfeed = gateway.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_systemd_unit_is_notify_with_watchdog_and_restart() -> None:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(ROOT / "deploy" / "rodfeed.service")
    service = unit["Service"]
    assert service["Type"] == "notify"
    assert service["Restart"] == "on-failure"
    assert service["WatchdogSec"]
    assert "rodfeed run" in service["ExecStart"]
    assert service["User"] != "root"
    assert "AF_CAN" in service["RestrictAddressFamilies"]


def test_dockerfile_runs_the_service_as_non_root_with_a_health_check() -> None:
    text = (ROOT / "Dockerfile").read_text()
    final_stage = text.split("\nFROM ")[-1]
    user = re.search(r"^USER (\S+)", final_stage, re.MULTILINE)
    assert user is not None
    assert user.group(1).split(":")[0] not in ("root", "0")
    assert re.search(r"^HEALTHCHECK .*rodfeed.*health", final_stage, re.MULTILINE)
    assert re.search(r'^CMD \["run"\]', final_stage, re.MULTILINE)
    assert (
        "slim"
        in text.split("\n")[
            text.split("\n").index(
                next(line for line in text.split("\n") if line.startswith("FROM "))
            )
        ]
    )
    for source in re.findall(r"^COPY (?!--from)(.+) \S+$", text, re.MULTILINE):
        for path in source.split():
            assert (ROOT / path).exists(), path
