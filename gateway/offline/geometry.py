"""`rodfeed pose`: the theoretical feed pose of one set of sensor values (interfaces §2)."""

from __future__ import annotations

import numpy as np

from compensation.errors import Reason
from compensation.grid import out_of_range
from compensation.kinematics import Chain
from config.schema import RodfeedConfig
from gateway.shared.inputs import BadInputError
from gateway.shared.poses import pose_json


def pose(
    config: RodfeedConfig, height_mm: float, translation_mm: float, angle_deg: float
) -> dict[str, float]:
    query = np.array([[height_mm, translation_mm, angle_deg]])
    problem = out_of_range(query, config.working_range)[1][0]
    if problem is not None:
        raise BadInputError(f"{problem} (reason 0x{Reason.OUT_OF_RANGE:02x})")
    chain = Chain.from_config(config.rig)
    return pose_json(chain.poses(height_mm, translation_mm, angle_deg))
