"""Ground truth of a simulated rig: where the rod really must go.

The real rig differs from its nominal parameter table: link offsets and the feed
point are machined a few millimetres off, the rig stands slightly rotated and
shifted against the robot base, the gripper is mounted a little off its nominal
c0 and tilts, the flexible gripper sags with the feed frame's reach, and the
column has some play that is not geometric at all. Teaching adds the operator's
repeatability on top. `GroundTruth.from_seed` draws such a rig; two named
`structure`s give different mixes of those errors.

Pure: numpy in, numpy out; used by the demo, the simulated rig, the evaluation
and the tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from compensation.kinematics import Chain
from compensation.rotations import matrix_from_zyz_deg, zyz_deg_from_matrix
from config.schema import RigConfig

FloatArray = NDArray[np.float64]
Structure = Literal["geometric", "compliant"]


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
