"""No NaN and no infinity in any JSON rodfeed writes, over every method; and every method
refuses where its support is thin.

`fit --method auto` on the paper's 16 poses picked `kinematic+local`, whose answers
carried `max_std_mm: Infinity`: every `predict` died ("Out of range float values are
not JSON compliant"), and the std bound never refused it. Here every method is fitted
to the paper's data and to simulated data, and asked inside and far outside its
support, through the command line and in memory."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from compensation import registry
from compensation.errors import Reason
from compensation.registry import MethodSetup
from compensation.teaching import TeachingSet, format_query_csv, parse_teaching_csv
from config import RodfeedConfig
from drivers.sim.truth import GroundTruth
from gateway.cli import main as cli
from gateway.offline import prediction
from gateway.shared import fitting, models
from gateway.shared.rig_values import GatewayState
from gateway.telemetry.publish import Publisher
from tests.envelope import envelope
from tests.support.paths import PAPER_TABLE4
from tests.support.rig import WORKING_HIGH, WORKING_LOW, paper_sector_sensors

# The paper's 16 taught poses (Table 4), as ../shared/data has them.
PAPER_DATA = PAPER_TABLE4
METHODS = tuple(fitting.METHODS)
# Inside the paper's sector (H 100…200, θ 10…20) and far from it, all in the range: the
# first two beyond the support distance, the last within it (3 steps), where only the
# std bound refuses a fitted method.
INSIDE = ((150.0, 100.0, 15.0), (120.0, 300.0, 12.0), (180.0, -50.0, 18.0))
FAR = ((350.0, -400.0, -70.0), (50.0, 400.0, 80.0), (300.0, 0.0, 45.0))
BEYOND_SUPPORT = FAR[:2]


def strict(text: str) -> Any:
    """JSON as a strict reader takes it: NaN, Infinity and -Infinity are errors."""

    def refuse(token: str) -> None:
        raise AssertionError(f"{token} in {text[:200]}")

    return json.loads(text, parse_constant=refuse)


def numbers(node: Any) -> list[float]:
    if isinstance(node, dict):
        return [v for x in node.values() for v in numbers(x)]
    if isinstance(node, list):
        return [v for x in node for v in numbers(x)]
    return [float(node)] if isinstance(node, int | float) and not isinstance(node, bool) else []


def run_cli(capsys: pytest.CaptureFixture[str], *args: str | Path) -> tuple[int, list[Any], str]:
    status = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert "internal error" not in err, err
    return status, [strict(line) for line in out.splitlines()], err


def query_csv(path: Path) -> Path:
    """A lattice over the working range (5 x 5 x 7), the sector's inside and far."""
    axes = [
        np.linspace(lo, hi, n)
        for lo, hi, n in zip(WORKING_LOW, WORKING_HIGH, (5, 5, 7), strict=True)
    ]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    path.write_text(format_query_csv(np.vstack([lattice, INSIDE, FAR])))
    return path


def predict_everything(
    capsys: pytest.CaptureFixture[str], teach: Path, root: Path
) -> dict[str, dict[str, Any]]:
    """Every method fitted to `teach`, asked one query at a time and in a batch; what
    each answered and refused. Every line is strict JSON; no command fails inside."""
    queries = query_csv(root / "queries.csv")
    seen: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        model = root / f"{method}.json"
        status, fitted, err = run_cli(capsys, "fit", teach, "--out", model, "--method", method)
        assert status == 0, err
        strict(model.read_text())
        answered = refused = 0
        for query in (*INSIDE, *FAR):
            h, tr, t = (repr(v) for v in query)
            status, _, err = run_cli(
                capsys, "predict", model, "--height", h, "--translation", tr, "--angle", t
            )
            assert status in (0, 2), err
            answered += status == 0
            refused += status == 2
            if status == 2:
                assert err.count("\n") == 1
                assert "(reason 0x8" in err
        status, batch, err = run_cli(capsys, "predict", model, "--input", queries)
        assert status == 0, err
        assert len(batch) == len(queries.read_text().splitlines()) - 1
        for line in batch:
            assert all(math.isfinite(v) for v in numbers(line))
            detail = line.get("detail") or {}
            if "max_std_mm" in detail:  # a fitted method: its position std is bounded
                assert isinstance(detail["max_std_mm"], float)
                assert isinstance(detail["std_mm"], float)
        seen[method] = {
            "fitted": fitted[0]["method"],
            "single_answered": answered,
            "single_refused": refused,
            "batch_answered": sum("corrected" in line for line in batch),
            "batch": len(batch),
        }
    return seen


def test_every_method_on_the_papers_poses_writes_only_finite_json(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    seen = predict_everything(capsys, PAPER_DATA, tmp_path)
    assert seen["auto"]["fitted"] == "kinematic+local"
    # The paper's method answers inside its sector; the fitted ones know that 16 poses
    # leave their correction uncertain by 2-5 mm there, beyond max_std_mm (1 mm).
    assert seen["paper"]["single_answered"] == len(INSIDE)
    for method in ("kinematic", "kinematic+gp", "kinematic+local", "auto"):
        assert seen[method]["batch_answered"] == 0, (method, seen[method])


def test_every_method_on_simulated_poses_writes_only_finite_json(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, config: RodfeedConfig
) -> None:
    # The paper's layout on a simulated rig: 16 poses on the four lines of one sector.
    rng = np.random.default_rng(3)
    sensors = paper_sector_sensors(rng)
    truth = GroundTruth.from_seed(config.rig, 1, "compliant")
    teach = tmp_path / "teach.csv"
    from compensation.teaching import format_teaching_csv  # noqa: PLC0415

    teach.write_text(format_teaching_csv(TeachingSet(sensors, truth.teach(sensors, rng))))
    seen = predict_everything(capsys, teach, tmp_path)
    for method, what in seen.items():
        assert what["single_answered"] >= 1, (method, what)  # inside its support
        assert what["single_refused"] >= len(FAR), (method, what)  # far outside it


def paper_setup(config: RodfeedConfig, max_std_mm: float | None = None) -> MethodSetup:
    if max_std_mm is not None:
        compensation = config.compensation.model_copy(update={"max_std_mm": max_std_mm})
        config = config.model_copy(update={"compensation": compensation})
    return MethodSetup.from_config(config)


@pytest.fixture(scope="module")
def paper_teaching() -> TeachingSet:
    return parse_teaching_csv(PAPER_DATA.read_text())


@pytest.mark.parametrize("method", METHODS)
def test_every_method_refuses_far_outside_its_support_and_answers_inside(
    config: RodfeedConfig, paper_teaching: TeachingSet, method: str
) -> None:
    # A looser std bound (10 mm) than shipped: then every method answers inside the
    # paper's sector, and still none answers beyond its support.
    setup = paper_setup(config, max_std_mm=10.0)
    predictor = registry.fit(method, paper_teaching, setup).compile(setup)
    inside = predictor.predict(
        np.array([*paper_teaching.sensors, *INSIDE]), config.compensation.paper
    )
    assert list(inside.reason) == [0] * (16 + len(INSIDE)), inside.message
    far = predictor.predict(np.array(BEYOND_SUPPORT), config.compensation.paper)
    assert list(far.reason) == [Reason.NO_COMPENSATION] * len(BEYOND_SUPPORT), far.message


@pytest.mark.parametrize("method", ["kinematic", "kinematic+gp", "kinematic+local"])
def test_the_std_bound_refuses_every_fitted_method(
    config: RodfeedConfig, paper_teaching: TeachingSet, method: str
) -> None:
    # Inside the taught box, and 3 steps out (within the support distance): with the
    # shipped bound only the std refuses.
    setup = paper_setup(config)
    predictor = registry.fit(method, paper_teaching, setup).compile(setup)
    # (kinematic+local: its region ends nearer, and refuses it first.)
    cases = [np.array([INSIDE[0]]), np.array(INSIDE)]
    if method != "kinematic+local":
        cases.append(np.array([FAR[2]]))
    for queries in cases:
        answer = predictor.predict(queries, config.compensation.paper)
        assert set(answer.reason.tolist()) == {Reason.NO_COMPENSATION}
        assert all("max_std_mm" in str(m) for m in answer.message), answer.message
        detail = answer.detail(0, float)
        assert detail["max_std_mm"] == config.compensation.max_std_mm
        assert isinstance(detail["std_mm"], float)
        assert detail["std_mm"] > config.compensation.max_std_mm


@pytest.fixture(scope="module")
def paper_predictors(
    config: RodfeedConfig, paper_teaching: TeachingSet
) -> dict[str, models.Predictor]:
    out = {}
    for bound in (None, 10.0):
        setup = paper_setup(config, bound)
        for method in METHODS:
            out[f"{method}/{bound}"] = registry.fit(method, paper_teaching, setup).compile(setup)
    return out


# Anywhere in the range and a little beyond; half of them in the paper's sector, where
# the fitted models are taught (and where `kinematic+local` answers at all).
anywhere = st.tuples(
    *(st.floats(lo - 50, hi + 50) for lo, hi in zip(WORKING_LOW, WORKING_HIGH, strict=True))
)
in_sector = st.tuples(st.floats(75.0, 225.0), st.floats(-135.0, 465.0), st.floats(7.0, 23.0))


@envelope(examples=60)
@given(data=st.data(), queries=st.lists(anywhere | in_sector, min_size=1, max_size=4))
def test_a_predict_line_is_finite_json_without_mapping(
    config: RodfeedConfig,
    paper_predictors: dict[str, models.Predictor],
    data: st.DataObject,
    queries: list[tuple[float, float, float]],
) -> None:
    key = data.draw(st.sampled_from(sorted(paper_predictors)))
    predictor = paper_predictors[key]
    for answer in prediction.predict(
        config, predictor, np.array(queries, dtype=float), config.compensation.paper
    ):
        # The producers give finite numbers (or null) themselves: nothing left to map.
        json.dumps(answer.line, allow_nan=False)


@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda inner: (
            st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
        ),
        max_leaves=20,
    )
)
def test_the_writer_maps_or_refuses_every_number_that_is_not_finite(value: Any) -> None:
    from compensation.finite_json import NonFiniteError, dumps  # noqa: PLC0415

    text = dumps(value)
    strict(text)  # no NaN, Infinity or -Infinity token
    assert all(math.isfinite(v) for v in numbers(json.loads(text)))
    if any(isinstance(v, float) and not math.isfinite(v) for v in _leaves(value)):
        with pytest.raises(NonFiniteError):
            dumps(value, strict=True)
    else:
        assert dumps(value, strict=True) == text


def _leaves(node: Any) -> list[Any]:
    if isinstance(node, dict):
        return [v for x in node.values() for v in _leaves(x)]
    if isinstance(node, list):
        return [v for x in node for v in _leaves(x)]
    return [node]


class Captured:
    """What the MQTT link would publish (the link's queueing methods)."""

    def __init__(self) -> None:
        self.texts: list[str] = []

    def publish_event(self, text: str, priority: object = None) -> None:
        self.texts.append(text)

    def publish_retained(self, topic: str, text: str) -> None:
        self.texts.append(text)

    def publish(self, topic: str, text: str) -> None:
        self.texts.append(text)

    def publish_discovery(self, topic: str, text: str) -> None:
        self.texts.append(text)


class NoNotifier:
    def status(self, text: str) -> None:
        pass


def test_mqtt_payloads_carry_null_for_numbers_that_are_not_finite() -> None:
    import datetime as dt  # noqa: PLC0415

    mqtt = Captured()
    publisher = Publisher(mqtt, NoNotifier(), lambda: dt.datetime(2026, 1, 1, tzinfo=dt.UTC))  # type: ignore[arg-type]
    publisher.event("refused", message="x", std_mm=math.nan, bound=math.inf)
    publisher.state(
        GatewayState.READY, (), lambda: {"model": {"max": -math.inf}, "teaching": {"rows": 1}}
    )
    publisher.target({"corrected": {"x": math.nan, "y": 1.0}})
    assert len(mqtt.texts) == 3
    event, state, target = (strict(t) for t in mqtt.texts)
    assert (event["std_mm"], event["bound"]) == (None, None)
    assert state["model"]["max"] is None
    assert target["corrected"] == {"x": None, "y": 1.0}


def test_the_report_of_every_method_has_no_nan(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    report = tmp_path / "report"
    args: list[str | Path] = ["evaluate", PAPER_DATA, PAPER_DATA, "--report", report]
    for method in METHODS:
        args += ["--method", method]
    status, out, err = run_cli(capsys, *args)
    assert status == 0, err
    assert len(out) == 1 + len(METHODS)
    page = (report / "report.md").read_text()
    assert not re.search(r"\b(nan|inf|infinity)\b", page, re.IGNORECASE), page
