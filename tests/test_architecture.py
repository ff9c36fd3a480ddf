"""The house as docs/architecture.md draws it: layers and rooms as import-linter contracts,
no import circle, every module named in the document, a daemon that loads only its own
rooms, and no issue numbers where a user reads."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("config", "compensation", "drivers", "gateway")
ARCHITECTURE = ROOT / "docs" / "architecture.md"


def _modules() -> list[str]:
    """Every module of the four packages, dotted, from the files on disk."""
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] in {"__init__", "__main__"}:
                continue
            found.append(".".join(parts))
    return found


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append(
                        (child, iter(sorted(graph.find_modules_directly_imported_by(child))))
                    )
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_the_import_contracts_are_kept() -> None:
    lint = Path(sys.executable).with_name("lint-imports")
    done = subprocess.run(
        [str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert "0 broken" in done.stdout


def test_no_module_imports_itself_round_a_circle() -> None:
    # grimp reads function-level imports too: a local import cannot hide a circle.
    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    assert _cycles(graph) == []


def test_the_circle_finder_finds_a_circle() -> None:
    class Graph:
        modules = frozenset({"a", "b", "c"})

        def find_modules_directly_imported_by(self, module: str) -> set[str]:
            return {"a": {"b"}, "b": {"a"}, "c": {"a"}}[module]

    assert _cycles(Graph()) == [["a", "b"]]  # type: ignore[arg-type]


def _named_in_architecture() -> dict[str, set[str]]:
    """Each **`package/`** paragraph of docs/architecture.md and the names it gives in
    backticks."""
    named: dict[str, set[str]] = {}
    text = ARCHITECTURE.read_text(encoding="utf-8")
    for match in re.finditer(r"\*\*`([\w/]+)/`\*\*(.*?)(?=\n\n|\Z)", text, flags=re.S):
        named.setdefault(match.group(1), set()).update(re.findall(r"`([\w.]+)`", match.group(2)))
    return named


def test_docs_architecture_names_every_module_in_its_package() -> None:
    named = _named_in_architecture()
    missing = []
    for module in _modules():
        package, name = module.rsplit(".", 1)
        room = package.replace(".", "/")
        if name not in named.get(room, set()):
            missing.append(f"{module} (in the **`{room}/`** paragraph)")
    assert missing == [], "docs/architecture.md does not name: " + ", ".join(missing)


def test_docs_architecture_puts_no_module_in_the_wrong_package() -> None:
    # A name that is a module of another package, given under this one, is a module
    # drawn in the wrong room (names of functions and classes are welcome).
    modules = set(_modules())
    stems: dict[str, set[str]] = {}
    for module in modules:
        package, name = module.rsplit(".", 1)
        stems.setdefault(name, set()).add(package)
    wrong = []
    for room, names in _named_in_architecture().items():
        package = room.replace("/", ".")
        for name in names:
            elsewhere = stems.get(name, set())
            if elsewhere and package not in elsewhere:
                wrong.append(f"`{name}` under **`{room}/`** is in {sorted(elsewhere)}")
    assert wrong == []


DAEMON_IMPORTS = """
import json, sys
from gateway.cli import main
main.build_parser()
from gateway.service.root import Gateway, GatewayFault, Links
from gateway.telemetry.logs import setup_logging, startup_lines
print(json.dumps(sorted(sys.modules)))
"""


def test_the_daemon_loads_no_offline_commissioning_demo_dashboard_or_plotting() -> None:
    done = subprocess.run(
        [sys.executable, "-c", DAEMON_IMPORTS], cwd=ROOT, capture_output=True, text=True, check=True
    )
    loaded = json.loads(done.stdout)
    assert "gateway.service.root" in loaded
    unwanted = (
        "gateway.offline",
        "gateway.commissioning",
        "gateway.demo",
        "gateway.dashboard",
        "matplotlib",
        "rich",
        # The OPC UA server loads only with [opcua] enabled.
        "asyncua",
        "drivers.opcua.server",
    )
    stray = [m for m in loaded for u in unwanted if m == u or m.startswith(u + ".")]
    assert stray == []


SPARKPLUG_OFF_IMPORTS = """
import json, sys
from config import load_config
from gateway.service.root import Gateway, Links
links = Links.from_config(load_config(None, environ={}))
Gateway(load_config(None, environ={}), links)
print(json.dumps(sorted(sys.modules)))
"""


def test_the_daemon_without_sparkplug_loads_no_protobuf() -> None:
    # [sparkplug] is off by default: a rig without it pays nothing for it.
    done = subprocess.run(
        [sys.executable, "-c", SPARKPLUG_OFF_IMPORTS],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    loaded = json.loads(done.stdout)
    assert "gateway.service.root" in loaded
    stray = [
        m
        for m in loaded
        if m.startswith(("google.protobuf", "drivers.sparkplug", "gateway.telemetry.sparkplug"))
    ]
    assert stray == []


ISSUE_NUMBER = re.compile(r"\bissues? ?#?\d+\b|\(#\d+\)", re.IGNORECASE)
READ_BY_USERS = ("*.py", "*.md", "*.toml", "*.service", "*.conf", "*.sh", "Dockerfile", "dev")


@pytest.mark.parametrize("pattern", READ_BY_USERS)
def test_no_issue_numbers_in_code_or_docs(pattern: str) -> None:
    # An issue's number means nothing to a user or the next engineer: the reason does.
    found = []
    for path in sorted(ROOT.rglob(pattern)):
        relative = path.relative_to(ROOT)
        if relative.parts[0].startswith(".") or relative.parts[0] in {"build"}:
            continue
        if not path.is_file() or relative == Path("tests/test_architecture.py"):
            continue
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if ISSUE_NUMBER.search(line):
                found.append(f"{relative}:{number}: {line.strip()}")
    assert found == []
