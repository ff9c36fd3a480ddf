"""tests/support/lowest_versions.py: the constraints `./dev test` installs .venv-lowest under."""

from __future__ import annotations

import json
import re
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
from packaging.version import Version

from tests.support.lowest_versions import (
    FAST_TESTS,
    PYPROJECT,
    ROOT,
    check,
    fast_tests,
    lower_bounds,
    main,
)


def _pyproject(tmp_path: Path, dependencies: list[str]) -> Path:
    path = tmp_path / "pyproject.toml"
    path.write_text(
        f'[project]\nname = "x"\ndependencies = {json.dumps(dependencies)}\n', encoding="utf-8"
    )
    return path


def _constraints(capsys: pytest.CaptureFixture[str], pyproject: Path = PYPROJECT) -> list[str]:
    assert main(["constraints"], pyproject) == 0
    return capsys.readouterr().out.splitlines()


def test_the_constraints_are_the_lower_bounds_written_in_pyproject(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # Read the ">=" of each dependency here by a plain pattern, not by `packaging`.
    project = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"]
    written = {}
    for line in project["dependencies"]:
        found = re.fullmatch(r"([A-Za-z0-9_.-]+)\s*>=\s*([0-9][0-9.]*)\s*(,\s*<\s*[0-9.]+)?", line)
        assert found, f"{line!r}: not 'name>=low' with an optional ',<high'"
        written[found[1].lower().replace("_", "-")] = found[2]
    assert _constraints(capsys) == [f"{name}=={low}" for name, low in sorted(written.items())]


def test_each_kind_of_lower_bound_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pyproject = _pyproject(
        tmp_path,
        ["Some_Lib[extra]>=1.2,<2", "tilde~=3.4", "exact==5.0.1", "two>=1,>=1.5,!=1.6"],
    )
    assert _constraints(capsys, pyproject) == [
        "exact==5.0.1",
        "some-lib==1.2",
        "tilde==3.4",
        "two==1.5",
    ]


@pytest.mark.parametrize("dependency", ["nobound", "upper<3", "excluded!=1.0", "above>1.0"])
def test_a_dependency_without_a_lower_bound_is_refused(tmp_path: Path, dependency: str) -> None:
    pyproject = _pyproject(tmp_path, ["fine>=1", dependency])
    with pytest.raises(SystemExit, match="has no lower bound"):
        lower_bounds(pyproject)
    with pytest.raises(SystemExit, match=re.escape(repr(dependency))):
        main(["constraints"], pyproject)


def test_a_lower_bound_the_specifier_excludes_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="does not allow its own lower bound"):
        lower_bounds(_pyproject(tmp_path, ["odd>=2,!=2"]))


def test_check_fails_unless_each_dependency_is_at_its_lower_bound(
    capsys: pytest.CaptureFixture[str],
) -> None:
    installed = Version(version("pytest"))
    assert check({"pytest": installed}) == 0
    assert check({"pytest": Version("0.1")}) == 1
    assert "(lower bound is 0.1)" in capsys.readouterr().out
    assert check({"pytest": installed, "no-such-package-here": Version("1")}) == 1
    assert "not installed" in capsys.readouterr().out


def test_every_direct_dependency_has_fast_tests_that_exist() -> None:
    assert set(FAST_TESTS) == set(lower_bounds())
    for name, tests in FAST_TESTS.items():
        assert tests, name
        for test in tests:
            path, _, function = test.split("[")[0].partition("::")
            assert (ROOT / path).is_file(), test
            if function:
                assert f"def {function}(" in (ROOT / path).read_text(encoding="utf-8"), test
    ids = fast_tests()
    assert len(ids) == len(set(ids))


def test_an_unknown_command_prints_the_usage(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["nonsense"]) == 2
    assert "lowest_versions.py constraints" in capsys.readouterr().err
