"""`rodfeed evaluate --report DIR`: the page a commissioning engineer reads (Markdown with
PNG plots), made from what `gateway.commissioning.plan.evaluate` computed.

* a table of every method's errors on the held-out poses;
* per method, the position error over θ and H at three bands of L, on one colour scale
  for every method (the theoretical one saturates it: its errors are beyond the scale),
  the gripper's 2 mm tolerance marked on the scale, the taught poses in the legend, and
  the held-out poses a method refused drawn as such (a grey ×), not left blank;
* the binned median and 95th percentile of the position and orientation errors against
  the distance to the nearest taught pose, with the tolerances (2 mm, 1°) drawn;
* where a fitted method refused (0x84): the error it would have made there against
  its predictive std (or its support distance, where it has no std), with its bound, and
  the RMS of the refused against the answered: the evidence that it refuses where it
  would have been wrong.

All file writes are atomic, and none goes through a symbolic link planted in DIR (a
link at a file's name is replaced by the file); matplotlib loads only here.
"""

from __future__ import annotations

import datetime as dt
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compensation import methods
from compensation.evaluation import point_errors
from compensation.teaching import TeachingSet
from config.schema import RodfeedConfig
from drivers.files import FileStoreError, write_atomic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# The gripper's tolerance (interfaces §14, the demo's judge): what a rod may be off.
TOLERANCE_MM = 2.0
TOLERANCE_DEG = 1.0
# Bins of the distance plot: equal counts of held-out poses, at least this many each.
MIN_PER_BIN = 12
MAX_BINS = 12
# The error maps' fixed layout (figure fractions): three maps, the colour bar at the
# right, the legend below.
MAP_GRID = {"left": 0.05, "right": 0.89, "bottom": 0.21, "top": 0.86, "wspace": 0.06}
MAP_COLOURBAR = (0.905, 0.21, 0.013, 0.65)  # left, bottom, width, height


@dataclass(frozen=True)
class Refusals:
    """One fitted method's validity on the held-out poses (N,): the position error of
    its prediction had it not refused, which it refused (0x84), and why."""

    position_mm: np.ndarray
    refused: np.ndarray  # bool
    support_distance: np.ndarray
    std_mm: np.ndarray | None
    max_support_distance: float
    max_std_mm: float

    def rms(self, which: np.ndarray) -> float | None:
        values = self.position_mm[which]
        return float(np.sqrt(np.mean(values**2))) if len(values) else None


@dataclass(frozen=True)
class ReportData:
    """What the report plots: both sets, each method's predicted held-out poses (NaN
    rows where a method refused), and the fitted methods' refusals."""

    heldout: TeachingSet
    teaching: TeachingSet
    predicted: dict[str, np.ndarray]
    refusals: dict[str, Refusals] = field(default_factory=dict)


def _fmt(value: float | None) -> str:
    # No "nan" or "inf" on the page: a number that is not one is shown as none.
    return "—" if value is None or not math.isfinite(value) else f"{value:.3f}"


def _save(fig: Figure, path: Path) -> None:
    """The figure as a PNG at `path`, written as every file of the report is: rendered in
    memory, then atomically (a link planted at `path` is replaced, never written
    through)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    image = io.BytesIO()
    try:
        fig.savefig(image, format="png", dpi=90)
    finally:
        plt.close(fig)
    write_atomic(path, image.getvalue())


def colour_scale_mm(errors: Sequence[np.ndarray]) -> float:
    """One top of the colour scale for every method's map: the 98th percentile of the
    fitted methods' errors, and never below twice the tolerance (so that "within
    tolerance" always reads as the lower half of the scale)."""
    finite = [e[np.isfinite(e)] for e in errors]
    values = np.concatenate(finite) if finite else np.empty(0)
    top = float(np.percentile(values, 98)) if len(values) else 0.0
    return max(top, 2.0 * TOLERANCE_MM)


def binned(distance: np.ndarray, error: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bin centre, median, 95th percentile) of `error` against `distance`, in bins of
    equal counts of the answered poses; empty when too few."""
    ok = np.isfinite(error) & np.isfinite(distance)
    d, e = distance[ok], error[ok]
    bins = min(MAX_BINS, len(d) // MIN_PER_BIN)
    if bins < 1:
        return np.empty(0), np.empty(0), np.empty(0)
    order = np.argsort(d)
    groups = np.array_split(order, bins)
    centre = np.array([float(np.median(d[g])) for g in groups])
    median = np.array([float(np.median(e[g])) for g in groups])
    p95 = np.array([float(np.percentile(e[g], 95)) for g in groups])
    return centre, median, p95


# Longer than a screen: one figure, drawn step by step (maps per band, colour scale, taught poses).
def _error_maps(config: RodfeedConfig, data: ReportData, directory: Path) -> list[tuple[str, str]]:
    import matplotlib.pyplot as plt  # noqa: PLC0415

    heldout, teaching = data.heldout, data.teaching
    sensors = heldout.sensors
    working = config.working_range
    bands = np.linspace(working.translation_mm.min, working.translation_mm.max, 4)
    errors = {label: point_errors(p, heldout.poses)[0] for label, p in data.predicted.items()}
    top_mm = colour_scale_mm([e for label, e in errors.items() if label != "theoretical"])
    images: list[tuple[str, str]] = []
    for label, position in errors.items():
        # A fixed layout: matplotlib's constrained one took 40 % of the report's time.
        fig = plt.figure(figsize=(13, 4.6))
        axes = fig.subplots(1, 3, sharey=True, gridspec_kw=MAP_GRID)
        refused = ~np.isfinite(position)
        scatter = None
        for ax, lo, hi in zip(axes, bands[:-1], bands[1:], strict=True):
            sel = (sensors[:, 1] >= lo) & (sensors[:, 1] <= hi)
            scatter = ax.scatter(
                sensors[sel & ~refused, 2],
                sensors[sel & ~refused, 0],
                c=position[sel & ~refused],
                s=9,
                cmap="viridis",
                vmin=0.0,
                vmax=top_mm,
            )
            if (sel & refused).any():
                ax.scatter(
                    sensors[sel & refused, 2],
                    sensors[sel & refused, 0],
                    marker="x",
                    c="0.55",
                    s=10,
                    linewidths=0.7,
                    label="refused (no compensation here)",
                )
            taught = (teaching.sensors[:, 1] >= lo) & (teaching.sensors[:, 1] <= hi)
            ax.scatter(
                teaching.sensors[taught, 2],
                teaching.sensors[taught, 0],
                marker="+",
                c="red",
                s=30,
                linewidths=1.0,
                label="taught pose",
            )
            ax.set_title(f"L {lo:.0f}…{hi:.0f} mm")
            ax.set_xlabel("θ (°)")
        axes[0].set_ylabel("H (mm)")
        handles: dict[str, Any] = {}
        for ax in axes:
            for handle, text in zip(*ax.get_legend_handles_labels(), strict=True):
                handles.setdefault(text, handle)
        if handles:
            fig.legend(list(handles.values()), list(handles), loc="lower center", ncols=2)
        assert scatter is not None
        bar = fig.colorbar(
            scatter,
            cax=fig.add_axes(MAP_COLOURBAR),
            label=f"position error (mm); white line: the {TOLERANCE_MM:g} mm tolerance",
            extend="max",
        )
        bar.ax.axhline(TOLERANCE_MM, color="white", linewidth=2.0)
        share = f"{np.mean(position[~refused] <= TOLERANCE_MM):.0%}" if (~refused).any() else "—"
        note = f"; {int(refused.sum())} of {len(position)} refused" if refused.any() else ""
        fig.suptitle(f"{label}: position error over θ and H ({share} within tolerance{note})")
        name = f"map-{label.replace(' ', '').replace('(', '-').replace(')', '')}.png"
        name = name.replace("+", "_")
        _save(fig, directory / name)
        images.append((label, name))
    return images


def _against_distance(config: RodfeedConfig, data: ReportData, directory: Path) -> None:
    import matplotlib.pyplot as plt  # noqa: PLC0415

    heldout, teaching = data.heldout, data.teaching
    scale = config.compensation.support_scale
    if len(teaching):
        distance = methods.support_distance(
            teaching.sensors, heldout.sensors, np.array(scale.as_tuple())
        )
    else:
        distance = np.zeros(len(heldout))
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2), constrained_layout=True)
    axes: tuple[Axes, Axes] = (left, right)
    for index, label in enumerate(data.predicted):
        if label == "theoretical":
            continue
        colour = f"C{index}"
        errors = point_errors(data.predicted[label], heldout.poses)
        for ax, error in zip(axes, errors, strict=True):
            centre, median, p95 = binned(distance, error)
            if not len(centre):
                continue
            ax.plot(centre, median, "-o", color=colour, markersize=3, label=f"{label} median")
            ax.plot(centre, p95, "--", color=colour, label=f"{label} 95th percentile")
    for ax, tolerance, unit, what in (
        (left, TOLERANCE_MM, "mm", "position error (mm)"),
        (right, TOLERANCE_DEG, "°", "orientation error (°)"),
    ):
        ax.axhline(tolerance, color="black", linewidth=0.8, linestyle=":")
        ax.text(
            0.01,
            tolerance,
            f"tolerance {tolerance:g} {unit}",
            va="bottom",
            fontsize=8,
            transform=ax.get_yaxis_transform(),
        )
        ax.set_xlabel(
            "distance to the nearest taught pose\n(steps of "
            f"{scale.height_mm:g} mm in H, {scale.translation_mm:g} mm in L, "
            f"{scale.angle_deg:g}° in θ)"
        )
        ax.set_ylabel(what)
        ax.set_ylim(bottom=0.0)
        if ax.get_legend_handles_labels()[0]:  # no method answered: no legend
            ax.legend(fontsize=7)
    fig.suptitle("binned median and 95th percentile against distance to the taught poses")
    _save(fig, directory / "error-vs-distance.png")


# Longer than a screen: one figure and its page lines, drawn step by step.
def refusal_section(data: ReportData, directory: Path) -> list[str]:
    """The refused against the answered, per fitted method that refused anything: a plot
    (refusals.png: error against support distance, and against the predictive std where
    the method has one) and the page's lines; none when no method refused."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    shown = {label: r for label, r in data.refusals.items() if r.refused.any()}
    if not shown:
        return []
    fig, axes = plt.subplots(
        len(shown), 2, figsize=(11, 4.2 * len(shown)), constrained_layout=True, squeeze=False
    )
    rows = []
    for (by_distance, by_std), (label, r) in zip(axes, shown.items(), strict=True):
        known = np.isfinite(r.position_mm)
        far = known & r.refused & ~(r.support_distance <= r.max_support_distance)
        groups = (
            ("answered", known & ~r.refused, "C0", "."),
            ("refused: beyond the support", far, "0.5", "x"),
            ("refused: beyond the std bound", known & r.refused & ~far, "C3", "x"),
        )
        std = r.std_mm if r.std_mm is not None and np.isfinite(r.std_mm).any() else None
        panels = [(by_distance, r.support_distance, r.max_support_distance,
                   "distance to the nearest taught pose (support steps)")]  # fmt: skip
        if std is not None:
            panels.append((by_std, std, r.max_std_mm, "predictive std of the position (mm)"))
        else:
            by_std.set_axis_off()
        for ax, x, bound, xlabel in panels:
            for what, which, colour, marker in groups:
                if which.any():
                    n, rms = int(which.sum()), _fmt(r.rms(which))
                    ax.scatter(x[which], r.position_mm[which], s=10, color=colour, marker=marker,
                               label=f"{what}: {n}, RMS {rms} mm")  # fmt: skip
            if np.isfinite(bound):
                ax.axvline(bound, color="black", linewidth=0.8, linestyle=":")
            ax.axhline(TOLERANCE_MM, color="grey", linewidth=0.8, linestyle="--")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("position error had it answered (mm)")
            ax.set_ylim(bottom=0.0)
            ax.set_title(label, fontsize=9)
            ax.legend(fontsize=7)
        rows.append(
            f"| {label} | "
            + " | ".join(f"{int(w.sum())}, {_fmt(r.rms(w))}" for _, w, _, _ in groups)
            + " |"
        )
    _save(fig, directory / "refusals.png")
    return [
        "## Where the models refuse",
        "",
        "The position error a method would have made at the held-out poses it refused",
        "(0x84), against the error where it answered: a refusal belongs where the error",
        "would have been large. Count and position RMS (mm) of each group; on the plots",
        "the dotted line is the bound (`max_support_distance`, `max_std_mm`), the dashed",
        "one the tolerance.",
        "",
        "| method | answered | refused: beyond the support | refused: beyond the std bound |",
        "|---|---|---|---|",
        *rows,
        "",
        "![refusals](refusals.png)",
        "",
    ]


def _rows(lines: list[dict[str, Any]]) -> list[str]:
    rows = []
    for line in lines:
        if "error" in line and isinstance(line["error"], str):
            rows.append(f"| {line['method']} | — | — | — | — | — | {line['error']} |")
            continue
        pos, ori = line["position_mm"], line["orientation_deg"]
        note = f"picked {line['picked']}" if "picked" in line else ""
        if line.get("refused"):
            note += f" {line['refused']} refused"
        cells = [
            _fmt(pos["rms"]),
            _fmt(pos["p95"]),
            _fmt(pos["max"]),
            f"{_fmt(ori['rms'])} / {_fmt(ori['max'])}",
        ]
        rows.append(
            f"| {line['method']} | {line.get('taught_poses', '')} | {' | '.join(cells)} | {note} |"
        )
    return rows


def write_report(
    config: RodfeedConfig,
    directory: Path,
    lines: list[dict[str, Any]],
    data: ReportData,
    sources: tuple[Path, Path],
) -> Path:
    """The page and its plots in `directory`; the page's path."""
    import matplotlib  # noqa: PLC0415 - only the report needs it

    matplotlib.use("Agg")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FileStoreError(f"cannot write {directory}: {exc.strerror or exc}") from exc
    images = _error_maps(config, data, directory)
    _against_distance(config, data, directory)
    page = [
        "# rodfeed compensation report",
        "",
        f"Generated {dt.datetime.now(dt.UTC).isoformat(timespec='seconds')} by `rodfeed evaluate`.",
        f"Teaching set `{sources[0]}` ({len(data.teaching)} poses), held-out set "
        f"`{sources[1]}` ({len(data.heldout)} poses; their reported poses are the truth).",
        "",
        "| method | taught | position RMS mm | 95 % mm | max mm | orientation RMS / max ° | note |",
        "|---|---|---|---|---|---|---|",
        *_rows(lines),
        "",
        "Position error is the norm of the difference; orientation error is the angle of",
        "the rotation between predicted and true orientation. The gripper's tolerance is",
        f"{TOLERANCE_MM:g} mm and {TOLERANCE_DEG:g}°.",
        "",
        "## Error maps",
        "",
        "One colour scale for every method; a grey × is a held-out pose the method refused",
        "(0x84: no compensation there), a red + a taught pose.",
        "",
        *(f"### {label}\n\n![{label}]({name})\n" for label, name in images),
        "## Error against distance to the nearest taught pose",
        "",
        "![error vs distance](error-vs-distance.png)",
        "",
        *refusal_section(data, directory),
    ]
    path = directory / "report.md"
    write_atomic(path, "\n".join(page))
    return path
