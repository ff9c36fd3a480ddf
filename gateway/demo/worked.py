"""`rodfeed demo --worked-example`: the method alone, from counts to compensated poses.

No live system (that is `gateway/demo/live.py`, plain `rodfeed demo`), a worked
example on a simulated ZDY4500LK: the paper's sensor correction, the theoretical
poses of its Table 4, then a simulated rig (ground truth with geometric errors,
gripper sag, column play and teaching noise) taught on every boundary line, fitted
with the `paper` method in memory (with the checks of a model file on load), and
checked on held-out poses.
"""

from __future__ import annotations

import numpy as np

from compensation.evaluation import point_errors
from compensation.sensors import corrected_value, two_point_calibration
from compensation.teaching import TeachingSet
from config.schema import RodfeedConfig
from drivers.sim.truth import GroundTruth, operator_stops
from gateway.commissioning.plan import plan
from gateway.demo.terminal import heading, make_console, make_table
from gateway.offline import geometry
from gateway.shared import fitting, models, poses

PAPER_CALIBRATIONS = (
    ("lift", 1, 8282, 400.0, 4151, 200.5),
    ("translation", -9100, 9101, 880.0, 2068, 100.0),
    ("angle", 0, 1043, 90.0, 116, 10.0),
)
PAPER_POSES = ((100.02, -110.7, 20.04), (199.82, 439.9, 19.84))


# Longer than a screen: the worked example's printed story, section after section.
def run_demo(config: RodfeedConfig, seed: int, interactive: bool, held_out: int = 2000) -> int:
    plain = not interactive
    console = make_console(interactive, width=100)
    heading(console, "rodfeed demo: the paper's method on a simulated ZDY4500LK", plain=plain)

    table = make_table(
        "Sensor coefficient correction (method §2)",
        ("sensor", "counts", "span", "k'", "count", "factory k", "corrected", "true"),
        plain=plain,
    )
    for name, n1, n2, span, count, true in PAPER_CALIBRATIONS:
        sensor = getattr(config.sensors, name)
        k = two_point_calibration(n1, n2, span).coefficient
        factory = float(
            corrected_value(
                count, sensor.model_copy(update={"coefficient": sensor.factory_coefficient})
            )
        )
        fixed = float(corrected_value(count, sensor.model_copy(update={"coefficient": k})))
        table.add_row(
            name,
            f"{n1}…{n2}",
            f"{span:g}",
            f"{k:.9f}",
            str(count),
            f"{factory:.3f}",
            f"{fixed:.3f}",
            f"{true:g}",
        )
    console.print(table)

    table = make_table(
        "Theoretical feed poses (method §3)",
        ("H mm", "L mm", "θ °", "x", "y", "z", "a", "b", "c"),
        plain=plain,
    )
    for height, reach, theta in PAPER_POSES:
        pose = geometry.pose(config, height, reach, theta)
        table.add_row(
            f"{height:g}", f"{reach:g}", f"{theta:g}", *(f"{pose[k]:.3f}" for k in "xyzabc")
        )
    console.print(table)

    truth = GroundTruth.from_seed(config.rig, seed)
    rng = np.random.default_rng(seed)
    sensors = operator_stops(plan(config, None, seed, grid=True), rng)
    teaching = TeachingSet(sensors, truth.teach(sensors, rng))

    # In memory, through the method registry, with the checks a model file gets on load.
    model = fitting.fit_model(config, teaching, "paper", "the simulated teaching")
    predictor = models.checked_predictor(config, model, "the demo's paper model")
    fitted = model.summary("paper", len(teaching), poses.number)
    console.print(
        f"Taught {fitted['rows']} poses on {fitted['lines']} boundary lines "
        f"(teaching noise {truth.teaching_noise_mm} mm, "
        f"{truth.teaching_noise_deg}° per axis); model fitted and checked."
    )

    working = config.working_range
    queries = np.column_stack(
        [
            rng.uniform(working.height_mm.min, working.height_mm.max, held_out),
            rng.uniform(working.translation_mm.min, working.translation_mm.max, held_out),
            rng.uniform(working.angle_deg.min, working.angle_deg.max, held_out),
        ]
    )
    result = predictor.predict(queries, config.compensation.paper)
    real = truth.pose(queries)
    ok = result.answered
    table = make_table(
        f"{int(ok.sum())} held-out poses against the simulated truth",
        ("target", "RMS mm", "95 % mm", "max mm", "RMS °", "max °"),
        plain=plain,
    )
    for label, predicted in (
        ("theoretical", result.theoretical),
        ("compensated", result.corrected),
    ):
        position, angle = point_errors(predicted[ok], real[ok])
        table.add_row(
            label,
            f"{np.sqrt(np.mean(position**2)):.2f}",
            f"{np.percentile(position, 95):.2f}",
            f"{position.max():.2f}",
            f"{np.sqrt(np.mean(angle**2)):.3f}",
            f"{angle.max():.3f}",
        )
    console.print(table)
    return 0
