"""The decision at the heart of a feed cycle: sensors in, a target or a refusal out.

Pure and shared: the live gateway and `rodfeed replay` call the same `decide`,
so a recorded log is judged exactly as the rig would have judged it. Order of
the checks (first failing wins):

1. every sensor fresh, operational and plausible  (0x81 stale / not operational,
   0x85 implausible), from `drivers.can.encoders.SensorSnapshot`;
2. the pose inside the configured working range   (0x82);
3. compensation available for the region           (0x84);
4. the target inside the limits of interfaces §14   (0x84: finite, inside the robot's
   workspace, within the largest correction of the theoretical pose);
then the target is the compensated pose. Robot readiness (0x83) and the
handshake (0x86, 0x87) belong to the live cycle, not to this decision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from compensation.errors import Reason
from compensation.grid import out_of_range
from compensation.kinematics import Chain
from compensation.limits import TargetLimits, refuse_beyond_limits
from compensation.registry import Predictor
from config.schema import PaperWeights, RodfeedConfig, WorkingRangeConfig
from drivers.can.encoders import SensorSnapshot


@dataclass(frozen=True)
class SensorValues:
    height_mm: float | None
    translation_mm: float | None
    angle_deg: float | None
    counts: dict[str, int | None]

    @classmethod
    def from_snapshot(cls, snapshot: SensorSnapshot) -> SensorValues:
        return cls(
            snapshot.lift.value,
            snapshot.translation.value,
            snapshot.angle.value,
            {r.name: r.count for r in snapshot.readings},
        )

    def as_json(self) -> dict[str, Any]:
        # Nine decimals, as every rodfeed JSON (no 349.90943117999996).
        def rounded(value: float | None) -> float | None:
            return None if value is None else round(value, 9)

        return {
            "height_mm": rounded(self.height_mm),
            "translation_mm": rounded(self.translation_mm),
            "angle_deg": rounded(self.angle_deg),
            "counts": dict(self.counts),
        }


@dataclass(frozen=True)
class Decision:
    """A target (reason None) or a refusal with its interfaces-§4 reason code, and the
    refusal's own name when the code's is not the whole truth (`reason_name`: an EMCY's
    0x81 is `sensor_emergency`, `drivers.can.encoders.SensorHealth.refusal_name`)."""

    sensors: SensorValues
    reason: int | None
    message: str
    theoretical: np.ndarray | None = None  # (6,) canonical x…c
    target: np.ndarray | None = None
    method: str | None = None
    reason_name: str | None = None

    @property
    def refused(self) -> bool:
        return self.reason is not None


@dataclass(frozen=True)
class FeedPlanner:
    """What `decide` needs: the chain, the working range and, if any, a compiled model."""

    chain: Chain
    working: WorkingRangeConfig
    weights: PaperWeights
    limits: TargetLimits
    predictor: Predictor | None = None
    # Only an analysis (replay without a model) may hand out theoretical targets;
    # the live gateway without a model refuses every feed (0x84).
    allow_uncompensated: bool = False

    @classmethod
    def from_config(
        cls,
        config: RodfeedConfig,
        predictor: Predictor | None,
        *,
        allow_uncompensated: bool = False,
    ) -> FeedPlanner:
        return cls(
            Chain.from_config(config.rig),
            config.working_range,
            config.compensation.paper,
            TargetLimits.from_config(config.robot, config.compensation),
            predictor,
            allow_uncompensated,
        )

    def decide(self, snapshot: SensorSnapshot) -> Decision:
        values = SensorValues.from_snapshot(snapshot)
        refusal = snapshot.refusal()
        if refusal is not None:
            return Decision(values, int(refusal.outcome), refusal.message, reason_name=refusal.name)
        assert values.height_mm is not None
        assert values.translation_mm is not None
        assert values.angle_deg is not None
        query = np.array([[values.height_mm, values.translation_mm, values.angle_deg]])
        if self.predictor is None:
            bad, messages = out_of_range(query, self.working)
            if bad[0]:
                return Decision(values, int(Reason.OUT_OF_RANGE), messages[0] or "")
            if not self.allow_uncompensated:
                return Decision(
                    values, int(Reason.NO_COMPENSATION), "no compensation model is loaded"
                )
            theoretical = self.chain.poses(*query[0])[None]
            reason, message = refuse_beyond_limits(
                theoretical, theoretical, np.zeros(1, dtype=np.int64), [None], self.limits
            )
            if reason[0]:
                return Decision(values, int(reason[0]), message[0] or "", theoretical[0])
            return Decision(values, None, "uncompensated", theoretical[0], theoretical[0], None)
        result = self.predictor.predict(query, self.weights)
        reason, message = refuse_beyond_limits(
            result.theoretical, result.corrected, result.reason, result.message, self.limits
        )
        if reason[0]:
            return Decision(
                values,
                int(reason[0]),
                message[0] or "",
                None if np.isnan(result.theoretical[0, 0]) else result.theoretical[0],
            )
        return Decision(
            values,
            None,
            "compensated",
            result.theoretical[0],
            result.corrected[0],
            self.predictor.method,
        )
