"""Where rodfeed writes and what it reads: no write through a planted link, the modes the
umask allows, and a stated size limit for every kind of file it reads.

Real files, real symbolic links, real FIFOs; the commands as a user runs them."""

from __future__ import annotations

import json
import os
import resource
import stat
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from compensation import teaching as teaching_module
from compensation.errors import ModelFileError, TeachingDataError
from compensation.teaching import TEACHING_COLUMNS, parse_query_csv, parse_teaching_csv
from drivers.files import FileStoreError, append_durable, read_text, write_atomic
from gateway.errors import CommandError
from gateway.service.store import StateStore
from tests.support.cli import rodfeed
from tests.support.gateway_harness import running_system, wait_for
from tests.support.paths import PAPER_TABLE4

# The paper's 16 taught poses (Table 4), as ../shared/data has them.
PAPER_DATA = PAPER_TABLE4
PAPER = PAPER_DATA.read_text()
VICTIM = "a file rodfeed must never write\n"
# The limits as the modules state them (test_the_limits_are_the_stated_ones checks).
MAX_TEACHING_BYTES = 64 << 20
MAX_QUERY_BYTES = 128 << 20
MAX_MODEL_BYTES = 32 << 20
MAX_CALIBRATION_BYTES = 64 << 10
MAX_HEALTH_BYTES = 64 << 10
MAX_KEY_BYTES = 16 << 10


@pytest.fixture
def umask_027() -> Iterator[None]:
    old = os.umask(0o027)
    try:
        yield
    finally:
        os.umask(old)


def plant(link: Path, victim: Path, content: str = VICTIM) -> None:
    victim.write_text(content)
    link.symlink_to(victim)


# --- no write through a link --------------------------------------------------------


def test_evaluate_report_replaces_planted_links_and_leaves_their_victims(tmp_path: Path) -> None:
    teach = tmp_path / "teach.csv"
    teach.write_text(PAPER)
    report = tmp_path / "report"
    report.mkdir()
    victims = {}
    for name in ("report.md", "error-vs-distance.png", "map-paper.png", "map-theoretical.png"):
        victims[name] = tmp_path / f"victim-{name}"
        plant(report / name, victims[name])
    result = rodfeed("evaluate", teach, teach, "--method", "paper", "--report", report, check=False)
    assert result.returncode == 0, result.stderr
    for name, victim in victims.items():
        assert victim.read_bytes() == VICTIM.encode(), f"{name} was written through its link"
        assert not (report / name).is_symlink()
        assert (report / name).stat().st_size > 0
    assert (report / "report.md").read_text().startswith("# rodfeed compensation report")


async def test_a_taught_pose_is_never_appended_through_a_planted_link(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    victim = tmp_path / "victim.csv"
    plant(state / "teach.csv", victim, "")  # empty: a new teaching file, on the baseline

    async with running_system(tmp_path, model=None) as system:
        with pytest.raises(CommandError, match=r"teach\.csv.*symbolic link"):
            await system.gateway.teach("p1")
    assert victim.read_text() == ""
    assert (state / "teach.csv").is_symlink()  # left as it is, for the operator to see


async def test_the_health_file_replaces_planted_links(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    victim, other = tmp_path / "victim", tmp_path / "other"
    plant(state / "health.tmp", victim)  # the temporary name the health file once used
    plant(state / "health.json", other)

    async with running_system(tmp_path, model=None) as system:
        health = Path(system.config.paths.state_dir) / "health.json"
        await wait_for(lambda: not health.is_symlink(), 5.0, "health written")
    assert victim.read_text() == VICTIM
    assert other.read_text() == VICTIM
    health = json.loads((state / "health.json").read_text())
    assert health["state"] == "stopped"
    leftovers = {p.name for p in state.iterdir()} - {"health.json", "health.tmp"}
    assert not [n for n in leftovers if n.endswith(".tmp")]


def test_write_atomic_replaces_a_link_at_its_name(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    plant(tmp_path / "model.json", victim)
    write_atomic(tmp_path / "model.json", "new")
    assert victim.read_text() == VICTIM
    assert (tmp_path / "model.json").read_text() == "new"
    assert not (tmp_path / "model.json").is_symlink()


@pytest.mark.timeout(20)
@pytest.mark.parametrize("kind", ["link", "fifo", "directory"])
def test_an_append_refuses_anything_but_a_regular_file(tmp_path: Path, kind: str) -> None:
    target = tmp_path / "teach.csv"
    if kind == "link":
        plant(target, tmp_path / "victim")
    elif kind == "fifo":
        os.mkfifo(target)  # no reader: an open that waits for one never returns
    else:
        target.mkdir()
    with pytest.raises(FileStoreError, match=r"teach\.csv"):
        append_durable(target, "1,2\n", header="a,b\n")
    if kind == "link":
        assert (tmp_path / "victim").read_text() == VICTIM


def test_the_state_files_are_not_read_through_links(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    plant(store.calibration_path, tmp_path / "elsewhere.json", "{}")
    records = store.read_calibration()
    assert records.problem is not None
    assert "symbolic link" in records.problem


# --- modes ----------------------------------------------------------------------------


def test_write_atomic_gives_the_mode_the_umask_allows(tmp_path: Path, umask_027: None) -> None:
    target = tmp_path / "model.json"
    write_atomic(target, "one")
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    target.chmod(0o600)
    write_atomic(target, "two")  # the umask decides, not the file replaced
    assert stat.S_IMODE(target.stat().st_mode) == 0o640
    append_durable(tmp_path / "teach.csv", "x\n")
    assert stat.S_IMODE((tmp_path / "teach.csv").stat().st_mode) == 0o640


def test_a_fitted_model_is_readable_by_the_units_group(tmp_path: Path) -> None:
    teach, model = tmp_path / "teach.csv", tmp_path / "model.json"
    teach.write_text(PAPER)
    # As under the systemd unit: UMask=0027.
    command = [*rodfeed_argv(), "fit", str(teach), "--out", str(model)]
    result = subprocess.run(
        ["sh", "-c", 'umask 027 && exec "$0" "$@"', *command],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert stat.S_IMODE(model.stat().st_mode) == 0o640


def rodfeed_argv() -> list[str]:
    from tests.support.cli import RODFEED  # noqa: PLC0415

    return [RODFEED]


# --- sizes -----------------------------------------------------------------------------


def sparse(path: Path, size: int, head: bytes = b"") -> Path:
    """A file of `size` bytes that takes no room on disk (a hole after `head`)."""
    with path.open("wb") as handle:
        handle.write(head)
        handle.truncate(size)
    return path


def test_the_limits_are_the_stated_ones() -> None:
    import compensation.model_file  # noqa: PLC0415 - names of this change
    import compensation.signing  # noqa: PLC0415
    import gateway.service.store  # noqa: PLC0415

    stated = (
        teaching_module.MAX_TEACHING_BYTES,
        teaching_module.MAX_QUERY_BYTES,
        compensation.model_file.MAX_MODEL_BYTES,
        gateway.service.store.MAX_CALIBRATION_BYTES,
        gateway.service.store.MAX_HEALTH_BYTES,
        compensation.signing.MAX_KEY_BYTES,
    )
    assert stated == (
        MAX_TEACHING_BYTES,
        MAX_QUERY_BYTES,
        MAX_MODEL_BYTES,
        MAX_CALIBRATION_BYTES,
        MAX_HEALTH_BYTES,
        MAX_KEY_BYTES,
    )


@pytest.mark.parametrize(
    ("command", "limit", "what"),
    [
        (["fit", "{file}", "--out", "{out}"], MAX_TEACHING_BYTES, "teaching"),
        (["predict", "{model}", "--input", "{file}"], MAX_QUERY_BYTES, "queries"),
        (
            ["predict", "{file}", "--height", "150", "--translation", "0", "--angle", "15"],
            MAX_MODEL_BYTES,
            "model",
        ),
        (["sign-model", "{model}", "--key", "{file}"], MAX_KEY_BYTES, "key"),
    ],
)
def test_a_file_over_its_limit_is_refused_before_it_is_read(
    tmp_path: Path, model: Path, command: list[str], limit: int, what: str
) -> None:
    big = sparse(tmp_path / f"{what}.big", limit + 1, b"height_mm,translation_mm,angle_deg\n")
    copy = tmp_path / "model.json"
    copy.write_bytes(model.read_bytes())
    args = [a.format(file=big, out=tmp_path / "out.json", model=copy) for a in command]
    result = _limited(args)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1
    assert f"more than the {limit >> 20 or limit >> 10}" in result.stderr, result.stderr
    assert str(big) in result.stderr


def _limited(args: list[str]) -> subprocess.CompletedProcess[str]:
    """`rodfeed ARGS` with 1 GiB of address space at most: a reader that reads a file
    whole, or without end, fails instead of taking the machine's memory."""

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))

    environ = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    return subprocess.run(
        [*rodfeed_argv(), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=environ,
        preexec_fn=cap,  # a limit of the child alone, set before it execs
        check=False,
    )


def test_an_endless_query_stream_is_refused_at_its_limit(model: Path) -> None:
    result = _limited(["predict", str(model), "--input", "/dev/zero"])
    assert result.returncode == 2, result.stderr
    assert "/dev/zero: more than the 128 MiB" in result.stderr


def test_the_state_files_over_their_limit_are_refused_and_kept(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    sparse(store.calibration_path, MAX_CALIBRATION_BYTES + 1, b"{")
    records = store.read_calibration()
    assert records.problem is not None
    assert "more than the 64 KiB" in records.problem
    assert store.calibration_path.stat().st_size == MAX_CALIBRATION_BYTES + 1
    sparse(store.teaching_path, MAX_TEACHING_BYTES + 1, ",".join(TEACHING_COLUMNS).encode())
    with pytest.raises(CommandError, match="more than the 64 MiB"):
        store.append_taught([150.0, 0.0, 15.0], [0.0] * 6, label="x", taught_at="now")
    assert store.teaching_path.stat().st_size == MAX_TEACHING_BYTES + 1


def test_rodfeed_health_refuses_a_health_file_over_its_limit(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    sparse(state / "health.json", MAX_HEALTH_BYTES + 1, b'{"time": 1, "state": "ready"')
    config = tmp_path / "rodfeed.toml"
    config.write_text(f'[paths]\nstate_dir = "{state}"\n')
    result = rodfeed("health", "--config", config, check=False)
    assert result.returncode == 1
    assert "more than the 64 KiB" in json.loads(result.stdout)["reason"]


def test_the_row_limits_name_the_line_where_they_are_passed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(teaching_module, "MAX_TEACHING_ROWS", 3)
    monkeypatch.setattr(teaching_module, "MAX_QUERY_ROWS", 3)
    row = "150,0,15,184,1345,1062,0,165,-90\n"
    text = ",".join(TEACHING_COLUMNS) + "\n" + row * 4
    with pytest.raises(TeachingDataError, match=r"t\.csv:5: more than 3 taught poses"):
        parse_teaching_csv(text, "t.csv")
    assert len(parse_teaching_csv(text[: -len(row)], "t.csv")) == 3
    queries = "height_mm,translation_mm,angle_deg\n" + "150,0,15\n" * 4
    with pytest.raises(TeachingDataError, match=r"q\.csv:5: more than 3 queries"):
        parse_query_csv(queries, "q.csv")
    # An append to a full teaching file is refused, and the file stays readable.
    with pytest.raises(TeachingDataError, match="holds 3 taught poses"):
        teaching_module.teaching_append_text(
            text[: -len(row)], [150.0, 0.0, 15.0], [0.0] * 6, {}, ()
        )


def test_read_text_stops_at_its_limit_on_a_pipe(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    written: list[int] = []

    def writer() -> None:
        try:
            with fifo.open("wb") as handle:
                for _ in range(64):
                    handle.write(b"x" * 4096)
                    written.append(4096)
        except BrokenPipeError:
            pass

    thread = threading.Thread(target=writer, daemon=True)
    thread.start()
    start = time.monotonic()
    with pytest.raises(FileStoreError, match="more than the 8 KiB"):
        read_text(fifo, max_bytes=8 << 10)
    thread.join(5.0)
    assert time.monotonic() - start < 5.0
    assert sum(written) < 64 * 4096  # the reader went away, the writer did not finish


# --- large files off the event loop ----------------------------------------------------


async def test_the_teaching_file_is_never_parsed_on_the_event_loop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from gateway.service import taught  # noqa: PLC0415

    on_loop: list[bool] = []
    parsed = taught._parsed

    def spy(*args: Any, **kwargs: Any) -> Any:
        on_loop.append(threading.current_thread() is threading.main_thread())
        return parsed(*args, **kwargs)

    monkeypatch.setattr(taught, "_parsed", spy)
    state = tmp_path / "state"
    state.mkdir()
    row = "150.0,120.0,25.0,183.8,1345.0,1062.6,0.0,155.0,-90.0,old,2026-01-01\n"
    header = ",".join((*TEACHING_COLUMNS, "label", "taught_at")) + "\n"
    (state / "teach.csv").write_text(header + row * 50)

    async with running_system(tmp_path, model=None) as system:
        gateway = system.gateway
        assert gateway.state_json()["teaching"]["rows"] == 50
        await gateway.teach("p1")
        assert gateway.state_json()["teaching"]["rows"] == 51
        with (state / "teach.csv").open("a") as handle:  # by hand, meanwhile
            handle.write(row)
        await wait_for(lambda: gateway.state_json()["teaching"]["rows"] == 52, 5.0, "52")
    assert on_loop
    assert not any(on_loop), "the teaching file was parsed on the event loop's thread"


def test_fit_never_writes_a_model_larger_than_a_reader_takes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, config: Any
) -> None:
    import compensation.model_file  # noqa: PLC0415 - of this change
    from gateway.shared import fitting  # noqa: PLC0415

    monkeypatch.setattr(compensation.model_file, "MAX_MODEL_BYTES", 4096)
    teach = tmp_path / "teach.csv"
    teach.write_text(PAPER)
    out = tmp_path / "model.json"
    with pytest.raises(ModelFileError, match="more than the 4096 a model file may be"):
        fitting.fit(config, teach, out, "kinematic")
    assert not out.exists()
