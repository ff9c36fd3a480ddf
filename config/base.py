"""The bottom of the configuration schema (`config.schema`): the names of the rig's axes
and methods, the constrained number types, the CAN constants, and `Frozen`, the base of
every section (frozen, unknown keys are errors, every string usable as text).

Errors: `KeysError` (a ValueError) for a check across keys, naming them.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator

Vec3 = tuple[float, float, float]
Axis = Literal["x", "y", "z"]
# The rig's three axes, in one order everywhere: the sensor that reads each, the joint
# variable it drives in the link table, and the key of its corrected value (with unit).
SensorName = Literal["lift", "translation", "angle"]
SENSOR_NAMES: tuple[SensorName, ...] = ("lift", "translation", "angle")
JointVariable = Literal["height", "translation", "angle"]
JOINT_VARIABLES: tuple[JointVariable, ...] = ("height", "translation", "angle")
SENSOR_VALUE_KEYS = ("height_mm", "translation_mm", "angle_deg")
SENSOR_OF_VALUE_KEY: dict[str, SensorName] = dict(zip(SENSOR_VALUE_KEYS, SENSOR_NAMES, strict=True))
# The compensation methods, in the order `rodfeed methods` lists them: the one list of
# names. `compensation.registry` has one entry per name and checks so when it is imported
# (config is the bottom layer: it cannot ask the registry).
MethodName = Literal["paper", "kinematic", "kinematic+gp", "kinematic+local", "auto"]
METHOD_NAMES: tuple[MethodName, ...] = get_args(MethodName)
# How the paper's method fits each boundary line (interfaces §13): rodfeed's fit, which
# treats a spread below the teaching jitter as no rotation, or the paper's Kabsch as printed.
LineFitName = Literal["regularized", "as-printed"]
LINE_FIT_NAMES: tuple[LineFitName, ...] = get_args(LineFitName)
Finite = Annotated[float, Field(allow_inf_nan=False)]
# Durations that drive timers and loops: positive and at most an hour, so that no value
# can overflow a timer or turn a loop into a busy wait of its own.
Millis = Annotated[float, Field(gt=0, le=3_600_000, allow_inf_nan=False)]
# Periods of polling loops: at least 1 ms.
PeriodMillis = Annotated[float, Field(ge=1, le=3_600_000, allow_inf_nan=False)]
# A rig is metres across: a length (or an angle range) beyond a kilometre is a typo, and
# would overflow the chain's arithmetic (a link offset of 1e308 makes every pose infinite).
Length = Annotated[float, Field(ge=-1e6, le=1e6, allow_inf_nan=False)]
# Larger grids than this are a typo (a step of 1e-9), not a rig: the sector tables would
# exhaust memory.
MAX_GRID_NODES_PER_AXIS = 1000
# rig_id is one MQTT topic level: no separators or wildcards, not empty.
RIG_ID_PATTERN = r"^[^/+#\x00-\x1f\x7f]{1,64}$"
# Home Assistant's discovery prefix (interfaces §12): empty (discovery off), or one or more
# non-empty topic levels without wildcards; the gateway publishes under it, so a wildcard
# or an empty level would make topics the broker refuses or nobody subscribes to.
DISCOVERY_PREFIX_PATTERN = r"^$|^[^/+#\x00-\x1f\x7f]+(/[^/+#\x00-\x1f\x7f]+)*$"
# The encoders' position count is a signed 32-bit TPDO field (interfaces §4).
COUNT_MIN = -(2**31)
COUNT_MAX = 2**31 - 1
# The predefined connection set of CiA 301 the gateway uses beyond the configured bases:
# emergencies and SDO transfers of the encoders (interfaces §9).
EMCY_BASE = 0x080
SDO_RESPONSE_BASE = 0x580
SDO_REQUEST_BASE = 0x600


def topic_levels(value: str) -> str:
    """A `DISCOVERY_PREFIX_PATTERN` of at most 128 characters (a field validator)."""
    if len(value) > 128 or re.fullmatch(DISCOVERY_PREFIX_PATTERN, value) is None:
        raise ValueError(
            "must be empty (off) or MQTT topic levels like homeassistant or site/ha: at most "
            "128 characters, no '+', '#', control characters or empty level"
        )
    return value


class KeysError(ValueError):
    """A check across keys failed; `keys` are the dotted keys it involves."""

    def __init__(self, message: str, keys: tuple[str, ...]) -> None:
        super().__init__(message)
        self.keys = keys


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    @field_validator("*")
    @classmethod
    def _usable_text(cls, value: Any) -> Any:
        # Every string ends up in a path, a host or interface name, a C library or UTF-8
        # (MQTT, JSON, files): NUL cannot pass any of them, and a lone surrogate (JSON's
        # "\ud800", a variable that is not UTF-8) cannot be encoded at all.
        if isinstance(value, str):
            if "\x00" in value:
                raise ValueError("a NUL character cannot be used in a string")
            try:
                value.encode("utf-8")
            except UnicodeEncodeError:
                raise ValueError("not valid Unicode text (a lone surrogate)") from None
        return value
