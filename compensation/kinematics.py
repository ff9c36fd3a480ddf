"""The rig's kinematic chain, built from the link parameter table (method §3, Eq. 1–6).

Each link is a translation (its offset, plus a prismatic joint variable along an
axis), then a rotation (a revolute joint variable, times `angle_sign`, about an
axis). The feed point is fixed in the last frame. The tool orientation is the
chain's rotation, then the rod's 180° flip about y, then the gripper mounting
Rz(c0): for the ZDY4500LK, R(θ) = Ry(−θ) · Ry(180°) · Rz(c0).

All functions take arrays of corrected sensor values (mm, mm, degrees) of any
common shape and evaluate the whole batch in a handful of numpy operations.
Poses are (…, 6) arrays x, y, z (mm), a, b, c (degrees, canonical Z-Y-Z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from compensation.rotations import (
    Array,
    axis_rotation,
    nearest_branch_zyz_deg,
    zyz_deg_from_matrix,
)
from config.schema import RigConfig

_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
VARIABLES = ("height", "translation", "angle")
# The six columns of a pose, as every JSON and table of rodfeed names them.
POSE_KEYS = ("x", "y", "z", "a", "b", "c")


@dataclass(frozen=True)
class _LinkArrays:
    offset_mm: Array
    prismatic: int | None  # index into VARIABLES
    prismatic_axis: int
    revolute: int | None
    revolute_axis: str


@dataclass(frozen=True)
class Chain:
    """The forward kinematics of one rig, from its configuration."""

    links: tuple[_LinkArrays, ...]
    feed_point_mm: Array
    angle_sign: float
    tool_mount: Array  # Ry(180°) · Rz(c0)
    chart_reference_deg: Array

    @classmethod
    def from_config(cls, rig: RigConfig) -> Chain:
        links = tuple(
            _LinkArrays(
                offset_mm=np.asarray(link.offset_mm, dtype=np.float64),
                prismatic=None if link.prismatic is None else VARIABLES.index(link.prismatic),
                prismatic_axis=_AXIS_INDEX[link.prismatic_axis],
                revolute=None if link.revolute is None else VARIABLES.index(link.revolute),
                revolute_axis=link.revolute_axis,
            )
            for link in rig.links
        )
        mount = axis_rotation("y", np.array(180.0)) @ axis_rotation(
            "z", np.array(rig.gripper_c0_deg)
        )
        chain = cls(
            links,
            np.asarray(rig.feed_point_mm, dtype=np.float64),
            rig.angle_sign,
            mount,
            np.zeros(3),
        )
        # The chart for Euler differences: the orientation with every joint at zero,
        # split at the singularity with A = 0 (the limit from θ > 0 on the ZDY4500LK).
        _, rotation = chain.frames(np.zeros(1), np.zeros(1), np.zeros(1))
        reference = zyz_deg_from_matrix(rotation)[0]
        return cls(chain.links, chain.feed_point_mm, chain.angle_sign, mount, reference)

    def frames(
        self, height_mm: ArrayLike, translation_mm: ArrayLike, angle_deg: ArrayLike
    ) -> tuple[Array, Array]:
        """Feed-point positions (…, 3) and tool rotation matrices (…, 3, 3)."""
        variables = np.broadcast_arrays(
            np.asarray(height_mm, dtype=np.float64),
            np.asarray(translation_mm, dtype=np.float64),
            np.asarray(angle_deg, dtype=np.float64),
        )
        shape = variables[0].shape
        position = np.zeros((*shape, 3))
        rotation: Array | None = None  # None while the chain has not rotated yet
        for link in self.links:
            step = np.broadcast_to(link.offset_mm, (*shape, 3)).copy()
            if link.prismatic is not None:
                step[..., link.prismatic_axis] += variables[link.prismatic]
            position += step if rotation is None else np.einsum("...ij,...j->...i", rotation, step)
            if link.revolute is not None:
                turn = axis_rotation(link.revolute_axis, self.angle_sign * variables[link.revolute])
                rotation = turn if rotation is None else rotation @ turn
        if rotation is None:
            rotation = np.broadcast_to(np.eye(3), (*shape, 3, 3))
        position += np.einsum("...ij,j->...i", rotation, self.feed_point_mm)
        return position, rotation @ self.tool_mount

    def poses(
        self, height_mm: ArrayLike, translation_mm: ArrayLike, angle_deg: ArrayLike
    ) -> NDArray[np.float64]:
        """Theoretical feed poses (…, 6): x, y, z in mm, canonical Z-Y-Z a, b, c in degrees."""
        position, rotation = self.frames(height_mm, translation_mm, angle_deg)
        euler = zyz_deg_from_matrix(rotation, self.chart_reference_deg)
        return np.concatenate([position, euler], axis=-1)

    def poses_and_chart(
        self, height_mm: ArrayLike, translation_mm: ArrayLike, angle_deg: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Canonical poses (…, 6) and the same poses with the orientation in the rig's chart.

        The chart is the Z-Y-Z branch nearest to `chart_reference_deg`: continuous over
        the whole working range, B running through 180° (see `compensation.paper`).
        """
        canonical = self.poses(height_mm, translation_mm, angle_deg)
        chart = canonical.copy()
        chart[..., 3:] = nearest_branch_zyz_deg(
            canonical[..., 3:], np.broadcast_to(self.chart_reference_deg, canonical[..., 3:].shape)
        )
        return canonical, chart


def rig_from_chain(chain: Chain) -> RigConfig:
    """A rig configuration equivalent to a compiled chain (links named link1, link2 ...)."""
    links = []
    for k, link in enumerate(chain.links, start=1):
        entry: dict[str, object] = {"name": f"link{k}", "offset_mm": tuple(link.offset_mm)}
        if link.prismatic is not None:
            entry["prismatic"] = VARIABLES[link.prismatic]
            entry["prismatic_axis"] = "xyz"[link.prismatic_axis]
        if link.revolute is not None:
            entry["revolute"] = VARIABLES[link.revolute]
            entry["revolute_axis"] = link.revolute_axis
        links.append(entry)
    # tool_mount = Ry(180°) · Rz(c0): Rz(c0) = Ry(180°)ᵀ · tool_mount.
    rz = axis_rotation("y", np.array(180.0)).T @ chain.tool_mount
    c0 = float(np.degrees(np.arctan2(rz[1, 0], rz[0, 0])))
    return RigConfig.model_validate(
        {
            "links": links,
            "feed_point_mm": tuple(chain.feed_point_mm),
            "angle_sign": int(chain.angle_sign),
            "gripper_c0_deg": c0,
        }
    )
