"""The lowest allowed versions of rodfeed's direct dependencies, read from pyproject.toml.

    python tests/support/lowest_versions.py constraints  # "name==lower" a line, for pip -c
    python tests/support/lowest_versions.py check        # installed versions; fail if not lowest
    python tests/support/lowest_versions.py tests        # the fast tests to run at those versions

`./dev test` installs a second venv (.venv-lowest) under these constraints and runs the
fast tests in it, so every lower bound in `[project] dependencies` is one that works.
Each direct dependency must have a lower bound (`>=`, `~=` or `==`); the other packages
(the dev tools, the dependencies' own dependencies) resolve as usual.
"""

from __future__ import annotations

import sys
import tomllib
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = ROOT / "pyproject.toml"

# The fast tests that run against the lowest versions, by the direct dependency each one
# exercises: a few minutes in all, and every dependency named (tests/system/test_lowest_versions.py
# checks that each one in pyproject.toml is here). Paths are relative to the project root.
FAST_TESTS: dict[str, tuple[str, ...]] = {
    # The fake robot's Modbus server (its simulator API) and the mailbox's client.
    "pymodbus": (
        "tests/drivers/efort/test_fake_robot.py",
        "tests/drivers/efort/test_efort_mailbox.py",
        "tests/system/test_cli_fake_robot.py",
    ),
    # The MQTT link against a real Mosquitto, with TLS (paho-mqtt comes with aiomqtt).
    "aiomqtt": ("tests/drivers/mqtt/test_mqtt.py", "tests/drivers/mqtt/test_mqtt_tls.py"),
    "python-can": (
        "tests/drivers/can/test_can_contract.py",
        "tests/system/test_sim_rig_process.py",
    ),
    # python-can's udp_multicast bus: `rodfeed run` served by a `rodfeed sim-rig` process.
    "msgpack": ("tests/system/test_sim_rig_process.py",),
    "canopen": ("tests/drivers/can/test_canopen_devices.py", "tests/system/test_canopen_live.py"),
    "pydantic": ("tests/config/test_config.py",),
    "tomlkit": ("tests/config/test_config_show.py",),
    "prometheus-client": ("tests/gateway/telemetry/test_metrics.py",),
    "aiohttp": ("tests/gateway/telemetry/test_metrics.py",),
    # `rodfeed demo`: the worked example and the whole system, printed with rich.
    "rich": (
        "tests/gateway/demo/test_demo.py::test_demo_runs_the_worked_example",
        "tests/gateway/demo/test_demo.py::test_demo_runs_the_whole_system",
    ),
    # The commissioning report's PNG plots.
    "matplotlib": (
        "tests/gateway/commissioning/test_commissioning.py::test_evaluate_prints_one_line_per_method_and_writes_a_report",
    ),
    # Models signed and checked with Ed25519 keys openssl made: signing, verifying, the
    # kinds of key told apart (the gateway's own reload tests run on the host only).
    "cryptography": (
        "tests/compensation/test_model_signing.py::test_sign_model_signs_in_place_and_changes_nothing_else",
        "tests/compensation/test_model_signing.py::test_predict_refuses_a_shifted_signed_model",
        "tests/compensation/test_model_signing.py::test_key_files_are_told_apart",
        "tests/compensation/test_model_signing.py::test_the_model_reader_checks_the_signature",
    ),
    # The Sparkplug B payloads: the generated module at the oldest runtime it allows.
    "protobuf": (
        "tests/drivers/sparkplug/test_payloads.py",
        "tests/drivers/sparkplug/test_edge.py",
    ),
    # The OPC UA server against asyncua's own client, at the oldest asyncua it allows:
    # the tests that go through what the driver subclasses (sessions, security, limits,
    # the protocol's framing); the rest of the module runs on the host.
    "asyncua": tuple(
        f"tests/drivers/opcua/test_opcua.py::{name}"
        for name in (
            "test_browse_and_read_with_units_and_range",
            "test_a_subscription_sees_a_change_within_200_ms",
            "test_abort_is_for_everyone_and_feed_needs_a_user",
            "test_users_log_in_over_basic256sha256_with_a_trusted_certificate",
            "test_a_wrong_client_certificate_is_refused",
            "test_anonymous_is_refused_off_loopback",
            "test_hostile_arguments_are_refused_and_the_server_serves_on",
            "test_sessions_subscriptions_and_items_are_bounded",
            "test_a_request_of_too_many_nodes_is_refused",
            "test_garbage_on_a_raw_socket_never_stops_the_server",
        )
    ),
    "numpy": ("tests/compensation/test_kinematics.py", "tests/compensation/test_kabsch.py"),
    "scipy": ("tests/compensation/test_rotations.py", "tests/compensation/test_kabsch.py"),
}


def lower_bounds(pyproject: Path = PYPROJECT) -> dict[str, Version]:
    """Each direct dependency's lower bound, by its canonical name."""
    project = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]
    bounds: dict[str, Version] = {}
    for line in project["dependencies"]:
        requirement = Requirement(line)
        lows = [
            Version(spec.version)
            for spec in requirement.specifier
            if spec.operator in {">=", "~=", "=="}
        ]
        if not lows:
            raise SystemExit(f"lowest_versions: {line!r} has no lower bound (>=, ~= or ==)")
        low = max(lows)
        if not requirement.specifier.contains(low, prereleases=True):
            raise SystemExit(f"lowest_versions: {line!r} does not allow its own lower bound")
        bounds[canonicalize_name(requirement.name)] = low
    return bounds


def check(bounds: dict[str, Version]) -> int:
    """Print each direct dependency's installed version; 1 if one is not its lower bound."""
    wrong = 0
    for name, low in sorted(bounds.items()):
        try:
            installed = Version(version(name))
        except PackageNotFoundError:
            print(f"  {name:<20} not installed (lower bound {low})")
            wrong += 1
            continue
        mark = "" if installed == low else f"  (lower bound is {low})"
        wrong += installed != low
        print(f"  {name:<20} {installed}{mark}")
    return 1 if wrong else 0


def fast_tests() -> list[str]:
    """The node ids of FAST_TESTS, each once, in the order first named."""
    return list(dict.fromkeys(test for tests in FAST_TESTS.values() for test in tests))


def main(argv: list[str], pyproject: Path = PYPROJECT) -> int:
    bounds = lower_bounds(pyproject)
    if argv == ["constraints"]:
        for name, low in sorted(bounds.items()):
            print(f"{name}=={low}")
        return 0
    if argv == ["check"]:
        return check(bounds)
    if argv == ["tests"]:
        print("\n".join(fast_tests()))
        return 0
    print(__doc__.split("\n\n")[1], file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
