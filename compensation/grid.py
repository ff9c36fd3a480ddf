"""The working range and the sector grid (method §5, interfaces §2).

Grid nodes start at the working range's lower corner and step by the configured
sizes; a range that is not a whole number of steps gets a narrower last sector.
A boundary line is a node (H_k, θ_j) with the translation free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from config.schema import Interval, SectorGridConfig, WorkingRangeConfig

BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]
FloatArray = NDArray[np.float64]

# A range end closer than this to the last regular node adds no sliver sector.
_NODE_EPS = 1e-9


def _nodes(interval: Interval, step: float) -> FloatArray:
    count = int(np.floor((interval.max - interval.min) / step + _NODE_EPS))
    nodes = interval.min + step * np.arange(count + 1)
    if interval.max - nodes[-1] > _NODE_EPS * max(1.0, abs(interval.max)):
        nodes = np.append(nodes, interval.max)
    return np.asarray(nodes, dtype=np.float64)


def _within(interval: Interval, values: FloatArray) -> BoolArray:
    return (values >= interval.min) & (values <= interval.max)


def out_of_range(
    sensors: FloatArray, working: WorkingRangeConfig
) -> tuple[BoolArray, list[str | None]]:
    """Per query (N, 3): whether it lies outside the working range, and why."""
    boxes = (working.height_mm, working.translation_mm, working.angle_deg)
    low = np.array([b.min for b in boxes])
    high = np.array([b.max for b in boxes])
    outside = ~((sensors >= low) & (sensors <= high))  # NaN compares False: outside too
    bad = np.asarray(outside.any(axis=1))
    reasons: list[str | None] = [None] * len(sensors)
    names = (("height", "mm"), ("translation", "mm"), ("angle", "°"))
    for i in np.flatnonzero(bad):
        axis = int(np.argmax(outside[i]))
        (name, unit), box = names[axis], boxes[axis]
        reasons[i] = (
            f"{name} {sensors[i, axis]:g} {unit} is outside the working range "
            f"[{box.min:g}, {box.max:g}] {unit}"
        )
    for exclusion in working.exclusions:
        inside = ~bad
        for bounds, values in zip(
            (exclusion.height_mm, exclusion.translation_mm, exclusion.angle_deg),
            sensors.T,
            strict=True,
        ):
            if bounds is not None:
                inside &= _within(bounds, values)
        label = f" {exclusion.name!r}" if exclusion.name else ""
        for i in np.flatnonzero(inside):
            reasons[i] = f"the pose lies in the excluded region{label} of the working range"
        bad = np.asarray(bad | inside)
    return bad, reasons


@dataclass(frozen=True)
class SectorGrid:
    height_nodes_mm: FloatArray
    angle_nodes_deg: FloatArray
    on_line_height_mm: float
    on_line_angle_deg: float

    @classmethod
    def from_config(cls, sectors: SectorGridConfig, working: WorkingRangeConfig) -> SectorGrid:
        return cls(
            _nodes(working.height_mm, sectors.height_step_mm),
            _nodes(working.angle_deg, sectors.angle_step_deg),
            sectors.on_line_height_mm,
            sectors.on_line_angle_deg,
        )

    @property
    def shape(self) -> tuple[int, int]:
        """Number of nodes (heights, angles): the boundary lines."""
        return len(self.height_nodes_mm), len(self.angle_nodes_deg)

    def nearest_node(
        self, height_mm: FloatArray, angle_deg: FloatArray
    ) -> tuple[IntArray, IntArray, BoolArray]:
        """Indices of the nearest node and whether it lies within the on-line tolerance."""
        k = _nearest(self.height_nodes_mm, height_mm)
        j = _nearest(self.angle_nodes_deg, angle_deg)
        near = (np.abs(height_mm - self.height_nodes_mm[k]) <= self.on_line_height_mm) & (
            np.abs(angle_deg - self.angle_nodes_deg[j]) <= self.on_line_angle_deg
        )
        return k, j, near

    def containing_sector(
        self, height_mm: FloatArray, angle_deg: FloatArray
    ) -> tuple[IntArray, IntArray]:
        """The sector (k, j) containing each query (the last one for the upper edge)."""
        return (
            _containing(self.height_nodes_mm, height_mm),
            _containing(self.angle_nodes_deg, angle_deg),
        )

    def neighbour_sectors(
        self, height_mm: FloatArray, angle_deg: FloatArray, k0: IntArray, j0: IntArray
    ) -> list[tuple[IntArray, IntArray]]:
        """For a query within the on-line tolerance of an edge of its sector (k0, j0), the
        sectors across that edge (interfaces §2: an edge point belongs to either)."""
        k1 = _neighbour(self.height_nodes_mm, height_mm, k0, self.on_line_height_mm)
        j1 = _neighbour(self.angle_nodes_deg, angle_deg, j0, self.on_line_angle_deg)
        return [(k1, j0), (k0, j1), (k1, j1)]


def _nearest(nodes: FloatArray, values: FloatArray) -> IntArray:
    upper = np.clip(np.searchsorted(nodes, values), 1, len(nodes) - 1)
    lower = upper - 1
    choose_upper = np.abs(nodes[upper] - values) < np.abs(values - nodes[lower])
    return np.asarray(np.where(choose_upper, upper, lower), dtype=np.intp)


def _containing(nodes: FloatArray, values: FloatArray) -> IntArray:
    index = np.searchsorted(nodes, values, side="right") - 1
    return np.asarray(np.clip(index, 0, len(nodes) - 2), dtype=np.intp)


def _neighbour(
    nodes: FloatArray, values: FloatArray, sector: IntArray, tolerance: float
) -> IntArray:
    """The adjacent sector across an edge within tolerance, else the sector itself."""
    last = len(nodes) - 2
    near_lower = (np.abs(values - nodes[sector]) <= tolerance) & (sector > 0)
    near_upper = (np.abs(values - nodes[sector + 1]) <= tolerance) & (sector < last)
    out = np.where(near_lower, sector - 1, np.where(near_upper, sector + 1, sector))
    return np.asarray(out, dtype=np.intp)
