"""Ground truth of a simulated rig: where the rod really must go.

The real rig differs from its nominal parameter table: link offsets and the feed
point are machined a few millimetres off, the rig stands slightly rotated and
shifted against the robot base, the gripper is mounted a little off its nominal
c0 and tilts, the flexible gripper sags with the feed frame's reach, and the
column has some play that is not geometric at all. Teaching adds the operator's
repeatability on top. `GroundTruth.from_seed` draws such a rig; two named
`structure`s give different mixes of those errors.

Against that truth, `judge_placement` says whether a target pose would have put the
rod where it really must go (its errors are the project's one pose-error function,
`compensation.evaluation.point_errors`), and the simulated operator teaches:
`operator_stops` is where they stop near a node (`TEACHING_JITTER`), `teach_positions`
what the gateway reads there and what the robot reports.

Pure: numpy in, numpy out; used by the demos, the commissioning commands, the
evaluation and the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from compensation.evaluation import point_errors
from compensation.kinematics import Chain
from compensation.rotations import matrix_from_zyz_deg, zyz_deg_from_matrix
from compensation.sensors import corrected_value
from compensation.teaching import TeachingSet
from config.base import SENSOR_NAMES
from config.schema import RigConfig
from drivers.sim.motion import SensorValues

if TYPE_CHECKING:
    from config.schema import SensorsConfig
    from drivers.sim.sensors import SensorTruth

FloatArray = NDArray[np.float64]
Structure = Literal["geometric", "compliant"]


class TeachingJitter(NamedTuple):
    """How far from a node an operator stops when teaching it: uniform within ±."""

    height_mm: float
    angle_deg: float


# The paper's operator stops within ±0.3 mm and ±0.2° of a node.
TEACHING_JITTER = TeachingJitter(height_mm=0.3, angle_deg=0.2)


@dataclass(frozen=True)
class GroundTruth:
    """A rig as it really is. `pose(sensors)` is the true feed pose, (N, 6)."""

    chain: Chain  # the rig's true geometry
    base_rotation: FloatArray  # (3, 3) rig frame in the robot base frame
    base_offset_mm: FloatArray  # (3,)
    tool_tilt: FloatArray  # (3, 3) gripper mounting error, in the tool frame
    sag_mm_at_full_reach: float  # gripper compliance, down along world z
    play_mm: float  # non-geometric column play amplitude
    teaching_noise_mm: float
    teaching_noise_deg: float

    @classmethod
    def from_seed(
        cls, rig: RigConfig, seed: int = 0, structure: Structure = "geometric"
    ) -> GroundTruth:
        rng = np.random.default_rng(seed)
        scale_geometry = 1.0 if structure == "geometric" else 0.4
        links = tuple(
            link.model_copy(
                update={
                    "offset_mm": tuple(
                        float(v) + float(rng.normal(0.0, 1.5 * scale_geometry))
                        for v in link.offset_mm
                    )
                }
            )
            for link in rig.links
        )
        feed = tuple(
            float(v) + float(rng.normal(0.0, 1.0 * scale_geometry)) for v in rig.feed_point_mm
        )
        true_rig = rig.model_copy(
            update={
                "links": links,
                "feed_point_mm": feed,
                "gripper_c0_deg": rig.gripper_c0_deg + float(rng.normal(0.0, 0.3)),
            }
        )
        base = Rotation.from_rotvec(np.radians(rng.normal(0.0, 0.4, 3))).as_matrix()
        tilt = Rotation.from_rotvec(np.radians(rng.normal(0.0, 0.5, 3))).as_matrix()
        compliant = structure == "compliant"
        return cls(
            chain=Chain.from_config(true_rig),
            base_rotation=base,
            base_offset_mm=rng.normal(0.0, 1.0, 3) * np.array([5.0, 12.0, 4.0]),
            tool_tilt=tilt,
            sag_mm_at_full_reach=3.0 if compliant else 0.8,
            play_mm=1.2 if compliant else 0.3,
            teaching_noise_mm=0.3,
            teaching_noise_deg=0.15,
        )

    def pose(self, sensors: FloatArray) -> FloatArray:
        """True feed poses (N, 6) for true sensor values (N, 3) h, l, θ."""
        s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        h, tr, t = s[:, 0], s[:, 1], s[:, 2]
        position, rotation = self.chain.frames(h, tr, t)
        position = position @ self.base_rotation.T + self.base_offset_mm
        reach = np.clip((tr + 440.0) / 880.0, 0.0, 1.0)
        position[:, 2] -= self.sag_mm_at_full_reach * reach**2 * np.cos(np.radians(t))
        position[:, 0] += self.play_mm * np.sin(np.radians(2.0 * t)) * np.cos(np.pi * h / 400.0)
        position[:, 1] += 0.5 * self.play_mm * np.sin(np.pi * h / 200.0)
        rotation = self.base_rotation @ rotation @ self.tool_tilt
        euler = zyz_deg_from_matrix(rotation, self.chain.chart_reference_deg)
        return np.concatenate([position, euler], axis=-1)

    def teach(self, sensors: FloatArray, rng: np.random.Generator) -> FloatArray:
        """What the robot reports after an operator taught these positions: truth + noise."""
        truth = self.pose(sensors)
        n = len(truth)
        noisy = truth.copy()
        noisy[:, :3] += rng.normal(0.0, self.teaching_noise_mm, (n, 3))
        wobble = Rotation.from_rotvec(
            np.radians(rng.normal(0.0, self.teaching_noise_deg, (n, 3)))
        ).as_matrix()
        noisy[:, 3:] = zyz_deg_from_matrix(matrix_from_zyz_deg(truth[:, 3:]) @ wobble, truth[:, 3:])
        return noisy


@dataclass(frozen=True, slots=True)
class PlacementVerdict:
    """Would the rod go in, and how far the target is from where it really must go."""

    success: bool
    position_error_mm: float
    angle_error_deg: float


def judge_placement(
    target_pose: Sequence[float] | FloatArray,
    true_values: SensorValues | Sequence[float],
    truth: GroundTruth,
    *,
    position_tolerance_mm: float = 2.0,
    angle_tolerance_deg: float = 1.0,
) -> PlacementVerdict:
    """Would the rod go in if the robot went to `target_pose` (x, y, z mm; A, B, C deg
    Z-Y-Z) while the rig truly stands at `true_values`? The orientation error is the
    angle of the relative rotation: Euler differences mislead near B = 0."""
    target = np.asarray(target_pose, dtype=np.float64).reshape(1, 6)
    true_pose = truth.pose(np.asarray(true_values, dtype=np.float64).reshape(1, 3))
    position_mm, angle_deg = point_errors(target, true_pose)
    position_error_mm, angle_error_deg = float(position_mm[0]), float(angle_deg[0])
    return PlacementVerdict(
        success=position_error_mm <= position_tolerance_mm
        and angle_error_deg <= angle_tolerance_deg,
        position_error_mm=position_error_mm,
        angle_error_deg=angle_error_deg,
    )


def operator_stops(
    nodes: FloatArray, rng: np.random.Generator, jitter: TeachingJitter = TEACHING_JITTER
) -> FloatArray:
    """Where an operator told to teach at these true sensor positions (N, 3) h, l, θ
    really stops: each height and angle uniformly within ±`jitter` of its node."""
    stops = np.array(nodes, dtype=np.float64)
    stops[:, 0] += rng.uniform(-jitter.height_mm, jitter.height_mm, len(stops))
    stops[:, 2] += rng.uniform(-jitter.angle_deg, jitter.angle_deg, len(stops))
    return stops


def read_values(
    true_values: FloatArray, encoders: SensorTruth, sensors: SensorsConfig
) -> FloatArray:
    """What the gateway reads (N, 3) at true sensor values (N, 3): the encoders' counts,
    with their true coefficient and zero errors, corrected with the configured ones."""
    rows = []
    for row in np.atleast_2d(np.asarray(true_values, dtype=np.float64)):
        counts = encoders.counts_for(SensorValues(*(float(v) for v in row)))
        rows.append(
            [
                float(corrected_value(count, getattr(sensors, name)))
                for name, count in zip(SENSOR_NAMES, counts, strict=True)
            ]
        )
    return np.array(rows, dtype=np.float64)


def teach_positions(
    true_values: FloatArray,
    truth: GroundTruth,
    encoders: SensorTruth,
    sensors: SensorsConfig,
    rng: np.random.Generator,
    *,
    exact: bool = False,
) -> TeachingSet:
    """An operator teaching the rod at these true sensor positions: the sensor columns
    are what the gateway reads, the poses what the robot reports (the truth, plus
    teaching noise unless `exact`, which makes a held-out set whose poses ARE truth)."""
    values = np.atleast_2d(np.asarray(true_values, dtype=np.float64))
    poses = truth.pose(values) if exact else truth.teach(values, rng)
    return TeachingSet(read_values(values, encoders, sensors), poses)
