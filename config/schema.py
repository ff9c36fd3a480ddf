"""The configuration schema: frozen pydantic models, unknown keys are errors.

One `RodfeedConfig` is loaded once (see `config.loader`) and handed to the
constructors that need a part of it. Units are in the key names. The names of the axes
and methods, the number types and `Frozen` are the layer below (`config.base`); the
sections of the links to the world (CAN, robot, MQTT, metrics, dashboard, OPC UA) are
`config.links`.

Error tree: validation errors are pydantic's `ValidationError`; the loader
translates them into `config.loader.ConfigError` naming the key and the file.
A check across sections raises `config.base.KeysError`, which names the keys it involves, so
that the loader can say which file or variable set them.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from typing import Annotated, Literal

from pydantic import ConfigDict, Field, field_validator, model_validator

from config.base import (
    COUNT_MAX,
    COUNT_MIN,
    EMCY_BASE,
    JOINT_VARIABLES,
    MAX_GRID_NODES_PER_AXIS,
    RIG_ID_PATTERN,
    SDO_REQUEST_BASE,
    SDO_RESPONSE_BASE,
    Axis,
    Finite,
    Frozen,
    JointVariable,
    KeysError,
    Length,
    LineFitName,
    MethodName,
    Millis,
    Vec3,
)
from config.links import (
    CanConfig,
    DashboardConfig,
    MetricsConfig,
    MqttConfig,
    OpcuaConfig,
    RobotConfig,
    SparkplugConfig,
)


class Link(Frozen):
    """One row of the link parameter table (method §3): a translation, then a rotation.

    The translation is `offset_mm`, plus the joint variable along `prismatic_axis`
    when the link has a prismatic joint. The rotation is about `revolute_axis` by
    `rig.angle_sign` times the joint variable (degrees) when it has a revolute joint.
    """

    name: str
    offset_mm: tuple[Length, Length, Length]
    prismatic: JointVariable | None = None
    prismatic_axis: Axis = "z"
    revolute: JointVariable | None = None
    revolute_axis: Axis = "y"

    @model_validator(mode="after")
    def _one_variable_per_kind(self) -> Link:
        if self.prismatic is not None and self.prismatic == self.revolute:
            raise ValueError(f"link {self.name!r} uses {self.prismatic!r} twice")
        return self


class RigConfig(Frozen):
    """Geometry of the rig: link table, feed point and gripper mounting."""

    model: str = "ZDY4500LK"
    links: tuple[Link, ...]
    feed_point_mm: tuple[Length, Length, Length]
    angle_sign: Literal[-1, 1] = -1
    gripper_c0_deg: Finite = -90.0

    # A field validator, so that the error's key is rig.links rather than rig.
    @field_validator("links")
    @classmethod
    def _each_variable_once(cls, links: tuple[Link, ...]) -> tuple[Link, ...]:
        seen: list[str] = []
        for link in links:
            for var in (link.prismatic, link.revolute):
                if var is None:
                    continue
                if var in seen:
                    raise ValueError(f"joint variable {var!r} appears in more than one link")
                seen.append(var)
        missing = [var for var in JOINT_VARIABLES if var not in seen]
        if missing:
            # A table without a joint gives every query of that axis the same pose.
            raise ValueError(f"the link table drives no joint by {', '.join(missing)}")
        if not any(link.revolute == "angle" for link in links):
            raise ValueError("the angle must drive a revolute joint")
        return links


class SensorConfig(Frozen):
    """A draw-wire encoder: value = coefficient · (count − zero_count) + zero_value."""

    coefficient: Finite
    factory_coefficient: Finite
    zero_count: int = Field(default=0, ge=COUNT_MIN, le=COUNT_MAX)
    zero_value: Finite = 0.0
    min_value: Finite
    max_value: Finite
    node_id: int = Field(ge=1, le=127)
    unit: Literal["mm", "deg"]
    # Faster than the axis can move (mm/s or °/s): a reading that jumps so is implausible
    # until readings agree again (interfaces §14).
    max_rate_per_s: float = Field(gt=0, le=1e6, allow_inf_nan=False)
    # Counts two readings at rest may differ by and still be noise: PDOs that reverse by
    # more, again and again, are two senders on one TPDO (drivers.can.watch).
    noise_counts: int = Field(default=3, ge=0, le=1_000_000)
    last_calibrated: dt.date | None = None
    # Set when the sensor was swapped: feeds are refused until it is zeroed after this.
    replaced_at: dt.date | None = None
    # CANopen device management (interfaces §9). Set: a node whose identity object
    # (0x1018 sub 4) reports another serial number is not used (health wrong_device).
    serial_number: int | None = Field(default=None, ge=0, le=0xFFFF_FFFF)
    # Set: written to the heartbeat producer time (0x1017) before the node is started.
    heartbeat_ms: int | None = Field(default=None, ge=0, le=0xFFFF)
    # False: the node's heartbeat time and TPDO1 event timer are left as they are.
    configure: bool = True

    @field_validator("coefficient", "factory_coefficient")
    @classmethod
    def _nonzero(cls, value: float) -> float:
        if value == 0.0:
            raise ValueError("a coefficient of 0 maps every count to the same value")
        return value

    @model_validator(mode="after")
    def _range_ordered(self) -> SensorConfig:
        if not self.min_value < self.max_value:
            raise ValueError("min_value must be below max_value")
        # A healthy value the encoder cannot report as a count would overflow the count
        # arithmetic (simulated rig, zeroing) instead of being refused.
        for name, value in (("min_value", self.min_value), ("max_value", self.max_value)):
            count = (value - self.zero_value) / self.coefficient + self.zero_count
            if not COUNT_MIN <= count <= COUNT_MAX:
                raise ValueError(
                    f"{name} = {value:g} {self.unit} is count {count:.3g} with this "
                    "coefficient and zero, beyond the encoder's signed 32-bit count"
                )
        return self


class SensorsConfig(Frozen):
    lift: SensorConfig
    translation: SensorConfig
    angle: SensorConfig

    @model_validator(mode="after")
    def _distinct_nodes(self) -> SensorsConfig:
        nodes = [self.lift.node_id, self.translation.node_id, self.angle.node_id]
        if len(set(nodes)) != len(nodes):
            raise ValueError(f"sensor node ids must differ, got {nodes}")
        return self


class Interval(Frozen):
    min: Length
    max: Length

    @model_validator(mode="after")
    def _ordered(self) -> Interval:
        if not self.min <= self.max:
            raise ValueError(f"min ({self.min}) must not exceed max ({self.max})")
        return self

    def contains(self, value: float) -> bool:
        return self.min <= value <= self.max


class Exclusion(Frozen):
    """A box of sensor space the rig cannot reach (hoses, roadway, column)."""

    name: str = ""
    height_mm: Interval | None = None
    translation_mm: Interval | None = None
    angle_deg: Interval | None = None


class WorkingRangeConfig(Frozen):
    """Where a feed may be asked for: a box minus excluded boxes. Never clamped."""

    height_mm: Interval
    translation_mm: Interval
    angle_deg: Interval
    exclusions: tuple[Exclusion, ...] = ()


class SectorGridConfig(Frozen):
    """The sector grid of method §5 and the on-line tolerance of interfaces §2."""

    height_step_mm: float = Field(gt=0, allow_inf_nan=False)
    angle_step_deg: float = Field(gt=0, allow_inf_nan=False)
    on_line_height_mm: float = Field(default=2.0, ge=0, allow_inf_nan=False)
    on_line_angle_deg: float = Field(default=0.5, ge=0, allow_inf_nan=False)
    min_points_per_line: int = Field(default=2, ge=1, le=10_000)


class PaperWeights(Frozen):
    """η1, η2, ω, τ of method §6 (Eq. 30–32)."""

    eta1: float = Field(default=0.5, ge=0, le=1, allow_inf_nan=False)
    eta2: float = Field(default=0.5, ge=0, le=1, allow_inf_nan=False)
    omega: float = Field(default=1.0, gt=0, le=100, allow_inf_nan=False)
    # Below 1 the direction weight 1/(τ + cos β) turns negative for obtuse β,
    # and the weights would leave [0, 1].
    tau: float = Field(default=1.0, ge=1, le=1e6, allow_inf_nan=False)

    @model_validator(mode="after")
    def _etas_sum_to_one(self) -> PaperWeights:
        if not math.isclose(self.eta1 + self.eta2, 1.0, abs_tol=1e-9):
            raise ValueError(f"eta1 + eta2 must be 1, got {self.eta1} + {self.eta2}")
        return self


# A unit of sensor space per axis: positive, and no smaller than a micrometre (or a
# micro-degree), so that sensor values divided by it stay finite.
AxisUnit = Annotated[float, Field(ge=1e-3, le=1e6, allow_inf_nan=False)]


class AxisScale(Frozen):
    """One length or angle per axis of sensor space, named as the corrected values are."""

    height_mm: AxisUnit
    translation_mm: AxisUnit
    angle_deg: AxisUnit

    def as_tuple(self) -> Vec3:
        """In the axis order of a sensor row: height, translation, angle."""
        return (self.height_mm, self.translation_mm, self.angle_deg)


# The kinematic identification's weight of orientation against position; the plan of
# poses to teach (`compensation.planning`) weighs its Jacobian the same way by default.
IDENTIFICATION_MM_PER_DEG = 10.0


class CompensationConfig(Frozen):
    # `model_key_file` is an operator's key (interfaces §15), not pydantic's: pydantic
    # before 2.10 warns on stderr of every command about a field named model_*.
    model_config = ConfigDict(frozen=True, extra="forbid", protected_namespaces=())

    model: str = "/var/lib/rodfeed/model.json"
    default_method: MethodName = "paper"
    # The paper's boundary-line fit (interfaces §13); `rodfeed fit --line-fit` overrides it.
    line_fit: LineFitName = "regularized"
    paper: PaperWeights = PaperWeights()
    # A fitted model (kinematic, kinematic+gp) answers only this close to a taught pose,
    # in steps of `support_scale`; farther, it refuses (0x84) instead of guessing.
    max_support_distance: float = Field(default=5.0, gt=0, le=1e3, allow_inf_nan=False)
    # kinematic+gp also refuses (0x84) where its predictive std (one sigma of the
    # correction) exceeds these: the GP does not know the error there.
    max_std_mm: float = Field(default=1.0, gt=0, le=1e3, allow_inf_nan=False)
    max_std_deg: float = Field(default=0.5, gt=0, le=180, allow_inf_nan=False)
    # One step of that distance: by default one step of the default sector grid.
    support_scale: AxisScale = AxisScale(height_mm=100.0, translation_mm=100.0, angle_deg=10.0)
    # The residual GP divides sensor values by these before its kernel sees them: the
    # nominal span of each axis, so that its length scales are fractions of the range.
    gp_input_scale: AxisScale = AxisScale(height_mm=400.0, translation_mm=880.0, angle_deg=180.0)
    # In the kinematic identification 1° of orientation residual weighs like this many mm.
    identification_mm_per_deg: float = Field(
        default=IDENTIFICATION_MM_PER_DEG, ge=1e-3, le=1e6, allow_inf_nan=False
    )
    # Before any mailbox write the target must be this close to the theoretical pose
    # (position distance, and the angle of the rotation between them): a correction
    # beyond it is a broken model, not a rig (interfaces §14).
    max_correction_mm: float = Field(default=30.0, gt=0, le=1000, allow_inf_nan=False)
    max_correction_deg: float = Field(default=3.0, gt=0, le=180, allow_inf_nan=False)
    # The commissioning authority's public key (PEM, Ed25519); set, a model must be
    # signed with its private key or it is not used (interfaces §15). Empty: not checked.
    model_key_file: str = ""


class TeachingConfig(Frozen):
    """Taught poses, live and in the teaching file `rodfeed fit` reads."""

    # Farther than these from the theoretical pose at its sensor values, a taught pose
    # is refused (the robot was elsewhere, or a sensor reads wrong): the paper's poses
    # are at most 20.4 mm and 2.14° off, simulated rigs at most 61 mm and 3.6°.
    max_deviation_mm: float = Field(default=100.0, gt=0, le=1e5, allow_inf_nan=False)
    max_deviation_deg: float = Field(default=10.0, gt=0, le=180, allow_inf_nan=False)


class PathsConfig(Frozen):
    state_dir: str = "/var/lib/rodfeed"  # teaching data, calibration records, the model
    log_dir: str = ""  # empty: log to stderr only (journald under systemd)


class MaintenanceConfig(Frozen):
    """The paper's field lessons: zero points go stale when the rig is taken apart."""

    last_reassembly: dt.date | None = None
    calibration_max_age_days: int = Field(default=180, ge=1, le=36_500)


class ServiceConfig(Frozen):
    """The gateway daemon's own rhythm."""

    state_period_ms: float = Field(default=1000.0, ge=10, le=3_600_000, allow_inf_nan=False)
    sensors_rate_hz: float = Field(default=10.0, gt=0, le=100, allow_inf_nan=False)
    nmt_poll_period_ms: float = Field(default=500.0, ge=10, le=3_600_000, allow_inf_nan=False)
    # The watchdog is fed only while the event loop answers within this lag.
    max_loop_lag_ms: Millis = 500.0
    # Feed requests waiting behind the one in progress; beyond, a request is refused busy.
    max_queued_requests: int = Field(default=16, ge=1, le=256)


class RodfeedConfig(Frozen):
    rig_id: str = "zdy4500lk-01"
    rig: RigConfig
    sensors: SensorsConfig
    working_range: WorkingRangeConfig
    sectors: SectorGridConfig
    compensation: CompensationConfig = CompensationConfig()
    teaching: TeachingConfig = TeachingConfig()
    can: CanConfig = CanConfig()
    robot: RobotConfig = RobotConfig()
    mqtt: MqttConfig = MqttConfig()
    sparkplug: SparkplugConfig = SparkplugConfig()
    paths: PathsConfig = PathsConfig()
    maintenance: MaintenanceConfig = MaintenanceConfig()
    service: ServiceConfig = ServiceConfig()
    metrics: MetricsConfig = MetricsConfig()
    dashboard: DashboardConfig = DashboardConfig()
    opcua: OpcuaConfig = OpcuaConfig()

    @field_validator("rig_id")
    @classmethod
    def _one_topic_level(cls, value: str) -> str:
        if re.fullmatch(RIG_ID_PATTERN, value) is None:
            raise ValueError(
                "must be one MQTT topic level: 1 to 64 characters, none of them "
                "'/', '+', '#' or a control character"
            )
        return value

    @model_validator(mode="after")
    def _grid_fits_in_memory(self) -> RodfeedConfig:
        for step_key, range_key in (
            ("height_step_mm", "height_mm"),
            ("angle_step_deg", "angle_deg"),
        ):
            step: float = getattr(self.sectors, step_key)
            interval: Interval = getattr(self.working_range, range_key)
            # Inf when the range's width overflows: refused as well.
            nodes = (interval.max - interval.min) / step + 1
            if not nodes <= MAX_GRID_NODES_PER_AXIS:
                raise KeysError(
                    f"a step of {step:g} over {interval.min:g} to {interval.max:g} makes "
                    f"{nodes:.3g} grid nodes (sectors.{step_key} over "
                    f"working_range.{range_key}); at most {MAX_GRID_NODES_PER_AXIS}",
                    (f"sectors.{step_key}", f"working_range.{range_key}"),
                )
        return self

    @model_validator(mode="after")
    def _can_ids_distinct(self) -> RodfeedConfig:
        owners: dict[int, tuple[str, tuple[str, ...]]] = {}

        def claim(can_id: int, what: str, keys: tuple[str, ...], sum_text: str) -> None:
            described = f"{what} ({sum_text})"
            if not 0 <= can_id <= 0x7FF:
                raise KeysError(f"CAN id of {described} is {can_id:#x}, beyond 11 bits", keys)
            if can_id in owners:
                other, other_keys = owners[can_id]
                raise KeysError(
                    f"CAN id {can_id:#05x} is both {other} and {described}", other_keys + keys
                )
            owners[can_id] = (described, keys)

        can = self.can
        for key, what in (
            ("nmt_id", "the NMT command"),
            ("plc_request_id", "the PLC request"),
            ("plc_answer_id", "the PLC answer"),
        ):
            claim(getattr(can, key), what, (f"can.{key}",), f"can.{key}")
        for name in ("lift", "translation", "angle"):
            node: int = getattr(self.sensors, name).node_id
            node_key = f"sensors.{name}.node_id"
            for base_key, what in (("tpdo1_base", "TPDO1"), ("heartbeat_base", "heartbeat")):
                claim(
                    getattr(can, base_key) + node,
                    f"the {name} sensor's {what}",
                    (f"can.{base_key}", node_key),
                    f"can.{base_key} + {node_key}",
                )
            for base, what in (
                (EMCY_BASE, "EMCY"),
                (SDO_RESPONSE_BASE, "SDO response"),
                (SDO_REQUEST_BASE, "SDO request"),
            ):
                claim(
                    base + node,
                    f"the {name} sensor's {what}",
                    (node_key,),
                    f"{base:#05x} + {node_key}",
                )
        return self
