"""The simulated rig's encoders as they really are.

Each encoder's true coefficient and zero differ a little from the configured
(corrected) ones, so the gateway's values are slightly off the truth, as on a real
rig. `SensorTruth` maps true sensor values to the counts the encoders send. Pure.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np

from config.base import SENSOR_NAMES

if TYPE_CHECKING:
    from config.base import SensorName
    from config.schema import SensorConfig, SensorsConfig
    from drivers.sim.motion import SensorValues

# Largest zero error drawn per encoder. One angle count (0.086°) already swings the feed
# point ~0.6 mm at its ~0.4 m from the pivot, so the angle gets less: a zero that far off
# is the "zero never re-taken" fault, which a scenario scripts on purpose.
DEFAULT_ZERO_OFFSET_COUNTS: Mapping[SensorName, int] = MappingProxyType(
    {"lift": 3, "translation": 3, "angle": 1}
)


@dataclass(frozen=True, slots=True)
class EncoderTruth:
    """One encoder as it really is: true value = coefficient · (count − zero_count) + v0."""

    name: SensorName
    node_id: int
    coefficient: float
    zero_count: int
    zero_value: float

    def count_for(self, value: float) -> int:
        count = round((value - self.zero_value) / self.coefficient + self.zero_count)
        if not -(2**31) <= count < 2**31:
            raise ValueError(f"{self.name}: {value} maps to {count}, beyond int32")
        return count

    def value_for(self, count: int) -> float:
        return self.coefficient * (count - self.zero_count) + self.zero_value

    @classmethod
    def drawn(
        cls,
        name: SensorName,
        configured: SensorConfig,
        rng: np.random.Generator,
        *,
        relative_error: float = 1e-4,
        zero_offset_counts: int = 3,
    ) -> EncoderTruth:
        """The configured k is the two-point corrected one: right to ~1e-4, not exactly;
        and the zero drifts by a few counts between zeroings."""
        epsilon = float(rng.normal(0.0, relative_error))
        offset = int(rng.integers(-zero_offset_counts, zero_offset_counts + 1))
        return cls(
            name=name,
            node_id=configured.node_id,
            coefficient=configured.coefficient * (1.0 + epsilon),
            zero_count=configured.zero_count + offset,
            zero_value=configured.zero_value,
        )


@dataclass(frozen=True, slots=True)
class SensorTruth:
    lift: EncoderTruth
    translation: EncoderTruth
    angle: EncoderTruth

    @property
    def encoders(self) -> tuple[EncoderTruth, EncoderTruth, EncoderTruth]:
        return (self.lift, self.translation, self.angle)

    def by_name(self, name: SensorName) -> EncoderTruth:
        encoder: EncoderTruth = getattr(self, name)
        return encoder

    def counts_for(self, values: SensorValues) -> tuple[int, int, int]:
        return (
            self.lift.count_for(values.height_mm),
            self.translation.count_for(values.translation_mm),
            self.angle.count_for(values.angle_deg),
        )

    @classmethod
    def from_config(
        cls,
        sensors: SensorsConfig,
        seed: int,
        *,
        relative_error: float = 1e-4,
        zero_offset_counts: Mapping[SensorName, int] | int = DEFAULT_ZERO_OFFSET_COUNTS,
    ) -> SensorTruth:
        rng = np.random.default_rng(seed)
        drawn = [
            EncoderTruth.drawn(
                name,
                getattr(sensors, name),
                rng,
                relative_error=relative_error,
                zero_offset_counts=(
                    zero_offset_counts
                    if isinstance(zero_offset_counts, int)
                    else zero_offset_counts[name]
                ),
            )
            for name in SENSOR_NAMES
        ]
        return cls(*drawn)

    @classmethod
    def exact(cls, sensors: SensorsConfig) -> SensorTruth:
        """Encoders exactly as configured (tests that want no calibration error)."""
        encoders = [
            EncoderTruth(
                name,
                getattr(sensors, name).node_id,
                getattr(sensors, name).coefficient,
                getattr(sensors, name).zero_count,
                getattr(sensors, name).zero_value,
            )
            for name in SENSOR_NAMES
        ]
        return cls(*encoders)
