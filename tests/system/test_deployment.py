"""What can be checked of the deployment here: the wheel, the unit file, the Dockerfile.

Interfaces §7 (the service) and §14 "Deployment" (its sandbox and the image's configuration).
"""

from __future__ import annotations

import configparser
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from config import load_config
from config.links import MetricsConfig
from gateway.cli import main as cli
from tests.support.paths import ROOT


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
    # The encoder's EDS: the CANopen master reads it from the installed package.
    assert "drivers/can/eds/draw_wire_encoder.eds" in names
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
    assert "rodfeed = gateway.cli.main:main" in zipfile.ZipFile(wheel).read(entry).decode()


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
    # Continuation lines joined: one instruction, one line.
    final_stage = re.sub(r"\\\n\s*", " ", text).split("\nFROM ")[-1]
    user = re.search(r"^USER (\S+)", final_stage, re.MULTILINE)
    assert user is not None
    assert user.group(1).split(":")[0] not in ("root", "0")
    assert re.search(r"^HEALTHCHECK .*rodfeed.*health", final_stage, re.MULTILINE)
    assert re.search(r'^ENTRYPOINT \["rodfeed"\]', final_stage, re.MULTILINE)
    assert re.search(r'^CMD \["run"[,\]]', final_stage, re.MULTILINE)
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
            assert path.startswith("--") or (ROOT / path).exists(), path


# --- the systemd unit's sandbox (interfaces §14 "Deployment") ------------------------------

UNIT = ROOT / "deploy" / "rodfeed.service"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
# systemd-analyze security calls 0.0-3.0 "OK"; above it is MEDIUM, EXPOSED or UNSAFE.
MAX_EXPOSURE = 3.0
needs_systemd_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None,
    reason="systemd-analyze is not installed (Debian package systemd; ./dev setup installs it)",
)


def _service_settings(path: Path) -> dict[str, list[str]]:
    """Every assignment of each [Service] key, in order (systemd keys may repeat)."""
    settings: dict[str, list[str]] = {}
    section = ""
    logical = ""
    for raw in path.read_text().splitlines():
        line = logical + raw.strip()
        if line.endswith("\\"):
            logical = line[:-1] + " "
            continue
        logical = ""
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
        elif section == "Service" and "=" in line:
            key, value = line.split("=", 1)
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


def _exposure(unit: Path) -> float:
    """The "Overall exposure level" systemd-analyze gives `unit`, read from the unit file alone."""
    assert SYSTEMD_ANALYZE is not None
    result = subprocess.run(
        [SYSTEMD_ANALYZE, "security", "--offline=true", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "SYSTEMD_COLORS": "0"},
        check=False,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout)
    assert match is not None, (
        f"no exposure level (exit {result.returncode}):\n{result.stdout}\n{result.stderr}"
    )
    return float(match.group(1))


@needs_systemd_analyze
def test_systemd_analyze_security_scores_the_unit_ok() -> None:
    exposure = _exposure(UNIT)
    assert exposure <= MAX_EXPOSURE, f"{UNIT.name} exposure {exposure} > {MAX_EXPOSURE}"


@needs_systemd_analyze
def test_the_exposure_check_fails_an_unhardened_unit(tmp_path: Path) -> None:
    bare = tmp_path / "bare.service"
    bare.write_text("[Service]\nExecStart=/opt/rodfeed/venv/bin/rodfeed run\n")
    assert _exposure(bare) > MAX_EXPOSURE


def test_the_sandbox_leaves_the_service_what_it_needs() -> None:
    service = _service_settings(UNIT)
    # SocketCAN interfaces exist only in the host's network namespace.
    assert service.get("PrivateNetwork", ["no"])[-1] in ("no", "false", "0")
    families = service["RestrictAddressFamilies"][-1].split()
    assert not families[0].startswith("~")
    # AF_UNIX: sd_notify; AF_INET(6): robot controller and broker; AF_CAN: the sensors.
    assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN"} <= set(families)
    assert service["StateDirectory"] == ["rodfeed"]
    assert service["LogsDirectory"] == ["rodfeed"]
    assert service["NotifyAccess"] == ["main"]
    # libffi closures (ctypes) and executable-stack libraries need W^X exceptions.
    assert service.get("MemoryDenyWriteExecute", ["no"])[-1] in ("no", "false", "0")
    # OpenBLAS calls mbind() (@resources) as numpy loads: a filtered call must fail with
    # EPERM, which OpenBLAS ignores, not kill the service with SIGSYS.
    assert service["SystemCallErrorNumber"] == ["EPERM"]
    # The service needs no privilege at all.
    assert service["CapabilityBoundingSet"] == [""]
    assert service["AmbientCapabilities"] == [""]
    assert service["User"] != ["root"]


def test_a_bad_configuration_exits_2_and_the_unit_does_not_restart_on_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in list(os.environ):
        if name.startswith("RODFEED_"):
            monkeypatch.delenv(name)
    bad = tmp_path / "rodfeed.toml"
    bad.write_text("[can]\nchanel = 'can0'\n")
    assert cli.main(["run", "--config", str(bad)]) == cli.EXIT_BAD_INPUT == 2
    service = _service_settings(UNIT)
    assert service["Restart"] == ["on-failure"]
    prevented = " ".join(service.get("RestartPreventExitStatus", [])).split()
    assert str(cli.EXIT_BAD_INPUT) in prevented


# --- the image's configuration (interfaces §14 "Deployment") -------------------------------


def _final_stage() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile's last stage, continuation lines joined."""
    joined = re.sub(r"\\\n\s*", " ", (ROOT / "Dockerfile").read_text())
    instructions = [
        (parts[0].upper(), parts[1] if len(parts) > 1 else "")
        for parts in (line.strip().split(None, 1) for line in joined.splitlines())
        if parts and not parts[0].startswith("#")
    ]
    last_from = max(i for i, (name, _) in enumerate(instructions) if name == "FROM")
    return instructions[last_from:]


def _image_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for name, args in _final_stage():
        if name != "ENV":
            continue
        words = shlex.split(args)
        if "=" not in words[0]:  # the old form: ENV KEY value
            env[words[0]] = " ".join(words[1:])
            continue
        for word in words:
            key, value = word.split("=", 1)
            env[key] = value
    return env


def _exec_form(name: str) -> list[str]:
    (args,) = [args for instruction, args in _final_stage() if instruction == name]
    if name == "HEALTHCHECK":
        args = args.split(" CMD ", 1)[1]
    form = json.loads(args)
    assert isinstance(form, list)
    return [str(word) for word in form]


def _config_path(command: list[str]) -> str:
    assert "--config" in command, command
    return command[command.index("--config") + 1]


def test_the_image_sets_no_rodfeed_variable() -> None:
    env = _image_env()
    assert env.get("PYTHONUNBUFFERED") == "1"
    assert [name for name in env if name.startswith("RODFEED_")] == []


def test_service_and_health_check_read_the_same_config_file_shipped_in_the_image() -> None:
    entrypoint = _exec_form("ENTRYPOINT")
    service = entrypoint + _exec_form("CMD")
    health = _exec_form("HEALTHCHECK")
    assert service[:2] == ["rodfeed", "run"]
    assert health[:2] == ["rodfeed", "health"]
    path = _config_path(service)
    assert _config_path(health) == path
    copies = [
        [word for word in args.split() if not word.startswith("--")]
        for name, args in _final_stage()
        if name == "COPY"
    ]
    assert [copy[:-1] for copy in copies if copy[-1] == path] == [["deploy/container.toml"]]


def test_a_mounted_config_file_decides_the_paths_in_the_image(tmp_path: Path) -> None:
    env = _image_env()
    volumes = json.loads(next(args for name, args in _final_stage() if name == "VOLUME"))
    # The bare image: the config it ships keeps state on the volume and logs on stderr.
    shipped = load_config(ROOT / "deploy" / "container.toml", environ=env)
    assert shipped.paths.state_dir in volumes
    assert shipped.paths.log_dir == ""
    assert Path(shipped.compensation.model).parent == Path(shipped.paths.state_dir)
    # `-v /etc/rodfeed:/etc/rodfeed:ro` puts the operator's file at the --config path.
    mounted = tmp_path / "rodfeed.toml"
    mounted.write_text(
        '[paths]\nstate_dir = "/srv/rig/state"\nlog_dir = "/srv/rig/log"\n\n'
        '[compensation]\nmodel = "/srv/rig/models/current.json"\n'
    )
    config = load_config(mounted, environ=env)
    assert config.paths.state_dir == "/srv/rig/state"
    assert config.paths.log_dir == "/srv/rig/log"
    assert config.compensation.model == "/srv/rig/models/current.json"


def test_the_unit_states_a_file_limit_the_listeners_stay_within() -> None:
    """LimitNOFILE is the unit's own, at most 1024 (python-can's select() on the CAN
    socket), and above what the gateway holds with its metrics listener full."""
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(ROOT / "deploy" / "rodfeed.service")
    limit = int(unit["Service"]["LimitNOFILE"])
    metrics = MetricsConfig()
    # The gateway's own (measured: about ten at start) with room to spare, and the
    # listener's: held, let in for their grace, being accepted (drivers.http).
    assert 64 + 3 * metrics.max_connections <= limit <= 1024
