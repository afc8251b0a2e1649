"""Scenes as data: the typed schema of diagrams/*.yaml and its strict loader.

A scene file holds Drake model directives (what is in the plant and where) plus the
settings of the systems that the builder wires around the plant: tactile modules, the
Madgwick filters, the arm or underactuated-gripper controllers, an optional "operator" that
turns a held object, and default input profiles for ``drake-tacto simulate``.

Loading is strict (pydrake's ``yaml_load_typed``): an unknown key, a missing required key
or a wrong type is an error that names the file and the key.
"""

import copy
import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from pydrake.common.yaml import yaml_load_typed
from pydrake.multibody.parsing import ModelDirective

from drake_tacto.systems.tactile import (
    MAX_RATE_SPREAD,
    MAX_SEED,
    SKIN_COMPLIANCES,
    TactileConfig,
    fastest_rate_hz,
    whole_steps,
)


@dataclass
class ArmConfig:
    """OpenMANIPULATOR-X joint-position control through the plant's built-in PD."""

    model: str = "arm"
    """Model instance name of the arm (with its jaws) in the directives."""
    home_q_rad: list[float] = field(default_factory=lambda: [0.0, -0.6, 0.3, 1.87])
    """Home joint positions j1..j4 [rad]; the default commanded position."""
    jaw_force_limit_N: float = 5.0
    """Gripping force limit of each jaw [N] (the PD effort limit of the jaw actuators)."""
    home_gripper_m: float = 0.019
    """Default jaw opening command [m] (−0.010 closed … 0.019 open)."""


@dataclass
class UnderactuatedGripperConfig:
    """Tendon-driven underactuated two-finger gripper (thesis chapter 2)."""

    model: str = "gripper"
    """Model instance name of the gripper in the directives."""
    r_proximal_m: float = 0.010
    """Tendon moment arm at the proximal joints [m]."""
    r_distal_m: float = 0.006
    """Tendon moment arm at the distal joints [m]."""
    tension_limit_N: float = 40.0
    """Maximum tendon tension [N]; commands are clipped to [0, limit]."""


@dataclass
class OperatorConfig:
    """An external "operator" hand that turns a held object about the vertical axis.

    A 0.5 kg "hand" body on a vertical revolute joint through the object's default position
    (shifted by ``axis_offset_m``) follows the commanded yaw with a PD actuator, and is
    coupled to the object by a linear bushing (a human grip: stiff in yaw, loose in
    translation).
    """

    body: str = "body"
    """Body of the object to turn."""
    model: str = "object"
    """Model instance of that body."""
    torsion_stiffness_Nm_rad: float = 0.3
    """Yaw stiffness of the grip [N·m/rad]."""
    torsion_damping_Nms_rad: float = 0.004
    """Yaw damping of the grip [N·m·s/rad]."""
    force_stiffness_N_m: float = 30.0
    """Translational stiffness of the grip [N/m] (loose: the gripper holds the object)."""
    force_damping_Ns_m: float = 0.3
    """Translational damping of the grip [N·s/m]."""
    axis_offset_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    """Offset (x, y) of the hand's turning axis from the object's axis, in the object's
    frame [m]."""


@dataclass
class MadgwickConfig:
    """Madgwick orientation filters, one per module, fed by the MARG streams."""

    gain: float = 0.1
    """Filter gain β (the real device's ROS pipeline used 0.1)."""
    use_magnetometer: bool = False
    """MARG variant when true, IMU (gyroscope + accelerometer) otherwise."""
    start_time_s: float = 0.0
    """From this time [s] on, each filter waits for its module to rest and starts there;
    earlier samples are ignored (the real pipeline started its filters with the device at
    rest, before a grasp)."""
    rest_samples: int = 30
    """Consecutive samples at rest (about 30 ms of MARG samples) whose mean accelerometer
    (and magnetometer) reading initialises a filter: a module still swinging or bouncing
    at ``start_time_s`` would otherwise start it tilted, and at a gain of 0.1 the filter
    corrects only about 10°/s (a module upside down: never)."""
    rest_acc_tol_m_s2: float = 0.3
    """Samples are at rest when each acceleration norm is within this of g [m/s²] and each
    lies within this of the first (the tilt, about 1.7°, holds) ..."""
    rest_gyro_tol_rad_s: float = 1.0
    """... and each rotation rate is below this [rad/s] (a turn about the vertical, such as
    the chapter 2 operator's, leaves the tilt that the accelerometer gives intact)."""
    calibrated: bool = False
    """Subtract each module's gyroscope bias and hard-iron offset, as a calibrated device
    does (the tactile bank's ``calibration`` output); false (every experiment's setting)
    filters the raw streams."""


@dataclass
class InputProfile:
    """A piecewise-linear signal for one exported input port (used by ``simulate``)."""

    port: str = ""
    """Exported input port name, e.g. ``arm.q_cmd``."""
    t_s: list[float] = field(default_factory=list)
    """Knot times [s], increasing."""
    values: list[list[float]] = field(default_factory=list)
    """One value vector per knot, in the port's units."""


@dataclass
class Scenario:
    """One scene: plant contents plus the systems around it."""

    name: str
    directives: list[ModelDirective]
    modules: list[str] = field(default_factory=list)
    """Model instance names of the tactile modules (each a models/sdf/tactile_module.sdf)."""
    time_step_s: float = 0.001
    """Discrete plant step [s]; the physics tick that the sensors sample."""
    contact_model: str = "hydroelastic_with_fallback"
    """Drake contact model: point, hydroelastic, hydroelastic_with_fallback."""
    discrete_contact_approximation: str = "lagged"
    """SAP's convex approximation of the contact problem: lagged (Drake's default: friction
    limits from the last step's normal forces), similar or sap."""
    sap_near_rigid_threshold: float = 1.0
    """SAP's near-rigid threshold β (dimensionless, >= 0; Drake's default 1): the ``sap``
    approximation caps a contact's stiffness at about 4π²m/(β²·dt²) for an effective mass
    m; ``lagged`` and ``similar`` ignore it (measured: BENCHMARKS.md)."""
    object_model: str = ""
    """Model instance whose free-body pose is exported as ``object.state`` ('' for none)."""
    arm: ArmConfig | None = None
    underactuated_gripper: UnderactuatedGripperConfig | None = None
    operator: OperatorConfig | None = None
    tactile: TactileConfig = field(default_factory=TactileConfig)
    madgwick: MadgwickConfig = field(default_factory=MadgwickConfig)
    duration_s: float = 2.0
    """Default duration of ``drake-tacto simulate`` [s]."""
    profiles: list[InputProfile] = field(default_factory=list)


class SceneError(ValueError):
    """A scene file that cannot be loaded or built; the message names the file and key."""


def load_scenario(path: "str | Path") -> Scenario:
    """Load and validate a scene file strictly."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: scene file not found")
    try:
        raw = yaml.load(path.read_text(), Loader=_AnyTagLoader)  # noqa: S506 (a SafeLoader subclass: builds no objects)
    except yaml.YAMLError as err:
        raise SceneError(f"{path}: not valid YAML: {err}") from None
    if not isinstance(raw, dict):
        raise SceneError(f"{path}: a scene file is a mapping of keys, got {type(raw).__name__}")
    _check_schema(raw, Scenario, "", path)
    try:
        scenario = yaml_load_typed(schema=Scenario, filename=str(path),
                                   defaults=_empty_scenario())
    except Exception as err:  # yaml_load_typed raises RuntimeError, TypeError, ...
        raise SceneError(f"{path}: key 'directives': {err}") from None
    _validate(scenario, path)
    return scenario


class _AnyTagLoader(yaml.SafeLoader):
    """SafeLoader that reads Drake's tags (``!Rpy``, ...) as plain mappings, for checking,
    and rejects a key given twice in one mapping (plain YAML keeps the last silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set[object] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<:` merges; its keys may be overridden
                continue
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, (str, int, float, bool)) and key is not None:
                raise yaml.constructor.ConstructorError(
                    None, None, "a key that is not a plain value (a string or a number)", key_node.start_mark)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} is given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


# YAML 1.2 floats, as Drake's loader reads them: PyYAML (YAML 1.1) reads 1e-3 as a string.
_AnyTagLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))
_AnyTagLoader.add_multi_constructor(
    "!", lambda loader, suffix, node: loader.construct_mapping(node)
    if isinstance(node, yaml.MappingNode) else loader.construct_scalar(node))


def _check_schema(raw: object, schema: type, key: str, path: Path) -> None:
    """Check keys and value types of ``raw`` against a config dataclass, naming the key."""
    if not isinstance(raw, dict):
        raise SceneError(f"{path}: key '{key}' must be a mapping, got {raw!r}")
    hints = typing.get_type_hints(schema)
    names = {f.name for f in dataclasses.fields(schema)}
    for name, value in raw.items():
        full = f"{key}.{name}" if key else str(name)
        if name not in names:
            raise SceneError(f"{path}: unknown key '{full}' (known: {sorted(names)})")
        _check_value(value, hints[name], full, path)
    required = [f.name for f in dataclasses.fields(schema)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    for name in required:
        if name not in raw:
            raise SceneError(f"{path}: missing key '{f'{key}.' if key else ''}{name}'")


def _check_value(value: object, hint: object, key: str, path: Path) -> None:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        if value is None:
            return
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        _check_schema(value, hint, key, path)
    elif origin is list:
        if not isinstance(value, list):
            raise SceneError(f"{path}: key '{key}' must be a list, got {value!r}")
        for i, item in enumerate(value):
            _check_value(item, args[0], f"{key}[{i}]", path)
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SceneError(f"{path}: key '{key}' must be a number, got {value!r}")
        if not math.isfinite(value):
            raise SceneError(f"{path}: key '{key}' must be a finite number, got {value!r}")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{path}: key '{key}' must be an integer, got {value!r}")
    elif hint is bool:
        if not isinstance(value, bool):
            raise SceneError(f"{path}: key '{key}' must be true or false, got {value!r}")
    elif hint is str:
        if not isinstance(value, str):
            raise SceneError(f"{path}: key '{key}' must be a string, got {value!r}")
    # Drake's own types (ModelDirective) are checked by yaml_load_typed.


def _empty_scenario() -> Scenario:
    return Scenario(name="", directives=[])


def _validate(s: Scenario, path: Path) -> None:
    if not s.name:
        raise SceneError(f"{path}: key 'name' must not be empty")
    if not s.directives:
        raise SceneError(f"{path}: key 'directives' is required and must not be empty")
    if s.time_step_s <= 0:
        raise SceneError(f"{path}: key 'time_step_s' must be positive, got {s.time_step_s}")
    if s.discrete_contact_approximation not in _APPROXIMATIONS:
        raise SceneError(f"{path}: key 'discrete_contact_approximation' must be one of "
                         f"{sorted(_APPROXIMATIONS)}, got {s.discrete_contact_approximation!r}")
    if not (math.isfinite(s.sap_near_rigid_threshold) and s.sap_near_rigid_threshold >= 0):
        raise SceneError(f"{path}: key 'sap_near_rigid_threshold' must be finite and >= 0, "
                         f"got {s.sap_near_rigid_threshold}")
    if s.contact_model not in _CONTACT_MODELS:
        raise SceneError(f"{path}: key 'contact_model' must be one of "
                         f"{sorted(_CONTACT_MODELS)}, got {s.contact_model!r}")
    ports: set[str] = set()
    for i, p in enumerate(s.profiles):
        if not p.port:
            raise SceneError(f"{path}: profiles[{i}]: key 'port' is required")
        if p.port in ports:
            raise SceneError(f"{path}: profiles[{i}]: port {p.port!r} has two profiles")
        ports.add(p.port)
        if len(p.t_s) != len(p.values) or not p.t_s:
            raise SceneError(f"{path}: profiles[{i}] ({p.port}): t_s and values need the "
                             f"same, non-zero length")
        if any(b <= a for a, b in zip(p.t_s, p.t_s[1:], strict=False)):
            raise SceneError(f"{path}: profiles[{i}] ({p.port}): t_s must increase")
        if len({len(v) for v in p.values}) != 1:
            raise SceneError(f"{path}: profiles[{i}] ({p.port}): key 'values': every row "
                             f"needs the same length, got {[len(v) for v in p.values]}")
    for key, ok, want in _value_rules(s):
        if not ok:
            raise SceneError(f"{path}: key '{key}' {want}, got {_lookup(s, key)!r}")
    repeated = sorted({m for m in s.modules if s.modules.count(m) > 1})
    if repeated:
        raise SceneError(f"{path}: key 'modules' names {repeated[0]!r} more than once")
    if any(d.add_directives or d.add_model_instance for d in s.directives):
        return  # models added elsewhere: the builder checks the names on the plant
    added = {d.add_model.name for d in s.directives if d.add_model}
    for key, names in (("modules", s.modules),
                       ("object_model", [s.object_model] if s.object_model else []),
                       ("arm.model", [s.arm.model] if s.arm else []),
                       ("underactuated_gripper.model",
                        [s.underactuated_gripper.model] if s.underactuated_gripper else [])):
        for name in names:
            if name not in added:
                raise SceneError(f"{path}: key '{key}' names model {name!r}, which the "
                                 f"directives do not add (they add {sorted(added)})")


_CONTACT_MODELS = {"point", "hydroelastic", "hydroelastic_with_fallback"}
_APPROXIMATIONS = {"lagged", "similar", "sap"}  # SAP only: the skins' springs need it


def _lookup(s: Scenario, key: str) -> object:
    value: object = s
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _value_rules(s: Scenario) -> list[tuple[str, bool, str]]:
    """(key, holds, what it must be) for every value the schema's types cannot express."""
    baro, marg, t = s.tactile.barometer, s.tactile.marg, s.tactile
    rules = [
        ("duration_s", s.duration_s > 0, "must be positive"),
        ("madgwick.gain", s.madgwick.gain >= 0, "must not be negative"),
        ("madgwick.start_time_s", s.madgwick.start_time_s >= 0, "must not be negative"),
        ("madgwick.rest_samples", s.madgwick.rest_samples >= 1, "must be at least 1"),
        ("madgwick.rest_acc_tol_m_s2", s.madgwick.rest_acc_tol_m_s2 >= 0, "must not be negative"),
        ("madgwick.rest_gyro_tol_rad_s", s.madgwick.rest_gyro_tol_rad_s >= 0,
         "must not be negative"),
        ("tactile.update_period_s", whole_steps(t.update_period_s, s.time_step_s) > 0,
         f"must be a positive whole number of plant steps (time_step_s {s.time_step_s} s)"),
        ("tactile.device_seed", t.device_seed is None or 0 <= t.device_seed <= MAX_SEED,
         f"must be in 0 … {MAX_SEED}"),
        ("tactile.barometer.rate_hz", baro.rate_hz > 0, "must be positive"),
        ("tactile.barometer.time_constant_s", baro.time_constant_s > 0, "must be positive"),
        ("tactile.barometer.sensitivity_kPa_per_N", baro.sensitivity_kPa_per_N > 0,
         "must be positive"),
        ("tactile.barometer.range_kPa",
         len(baro.range_kPa) == 2 and baro.range_kPa[0] < baro.range_kPa[1],
         "must be [low, high] with low < high"),
        ("tactile.barometer.bits", 1 <= baro.bits <= 24, "must be in 1 … 24"),
        ("tactile.barometer.baseline_kPa", len(baro.range_kPa) != 2
         or baro.range_kPa[0] < baro.baseline_kPa < baro.range_kPa[1],
         f"must lie inside tactile.barometer.range_kPa {baro.range_kPa}"),
        ("tactile.marg.rate_hz", marg.rate_hz > 0, "must be positive"),
        ("tactile.marg.acc_range_g", marg.acc_range_g > 0, "must be positive"),
        ("tactile.marg.gyro_range_dps", marg.gyro_range_dps > 0, "must be positive"),
        ("tactile.marg.mag_range_gauss", marg.mag_range_gauss > 0, "must be positive"),
        ("tactile.marg.earth_field_W_gauss", len(marg.earth_field_W_gauss) == 3,
         "must have 3 entries (x north, y west, z up)"),
    ]
    skin = t.skin
    rules.append(("tactile.skin.compliance", skin.compliance in SKIN_COMPLIANCES,
                  f"must be one of {', '.join(SKIN_COMPLIANCES)}"))
    for name in ("force_stiffness_N_per_m", "torque_stiffness_Nm_per_rad",
                 "force_damping_Ns_per_m", "torque_damping_Nms_per_rad"):
        values = getattr(skin, name)
        low_ok = all(v > 0 for v in values) if "stiffness" in name else all(v >= 0 for v in values)
        rules.append((f"tactile.skin.{name}",
                      len(values) == 3 and low_ok and all(math.isfinite(v) for v in values),
                      "must have 3 entries (x, y, z of the skin frame), each finite and "
                      + ("positive" if "stiffness" in name else "not negative")))
    hc = skin.hunt_crossley_dissipation_s_per_m
    rules.append(("tactile.skin.hunt_crossley_dissipation_s_per_m",
                  hc is None or (math.isfinite(hc) and hc >= 0),
                  "must be finite and not negative [s/m] (or null: the model file's)"))
    rules.append(("tactile.skin.hunt_crossley_dissipation_s_per_m",
                  hc is None or s.discrete_contact_approximation in ("lagged", "similar"),
                  f"is not used by discrete_contact_approximation "
                  f"{s.discrete_contact_approximation!r} (only by 'lagged' and 'similar')"))
    if skin.compliance == "springs" and len(skin.force_damping_Ns_per_m) == 3 \
            and len(skin.torque_damping_Nms_per_rad) == 3:
        # The springs along axis a also carry the torsional damping about a + 2.
        rules.append(("tactile.skin.force_damping_Ns_per_m", all(
            skin.force_damping_Ns_per_m[a] > 0 or skin.torque_damping_Nms_per_rad[(a + 2) % 3] == 0
            for a in range(3)), "must be positive along x, y, z where the torsional damping about "
            "z, x, y is (the springs carry both)"))
    for sensor, cfg in (("barometer", baro), ("marg", marg)):
        # Each module's rate is drawn as rate_hz·(1 + rate_spread·z), z standard normal.
        rules.append((f"tactile.{sensor}.rate_spread", cfg.rate_spread <= MAX_RATE_SPREAD,
                      f"must be at most {MAX_RATE_SPREAD}"))
        shortest_s = 0.25 / fastest_rate_hz(cfg.rate_hz, cfg.rate_spread) if cfg.rate_hz > 0 else 1.0
        rules.append((f"tactile.{sensor}.jitter_s", 0 <= cfg.jitter_s < shortest_s,
                      "must be in [0, a quarter of the shortest sample period, "
                      f"1 / (4 rate_hz (1 + 4 rate_spread)) = {shortest_s:.3g} s)"))
        for f in dataclasses.fields(cfg):
            if f.name.endswith(("noise_kPa", "spread_kPa", "rate_spread", "_noise_m_s2",
                                "_bias_m_s2", "_noise_rad_s", "_bias_rad_s", "_noise_gauss",
                                "hard_iron_gauss")):
                rules.append((f"tactile.{sensor}.{f.name}", getattr(cfg, f.name) >= 0,
                              "must not be negative"))
    if s.arm:
        rules += [
            ("arm.home_q_rad", len(s.arm.home_q_rad) == 4, "must have 4 entries (j1 … j4)"),
            ("arm.jaw_force_limit_N", s.arm.jaw_force_limit_N > 0, "must be positive"),
            ("arm.home_gripper_m", -0.010 <= s.arm.home_gripper_m <= 0.019,
             "must be within the jaw travel −0.010 … 0.019 m"),
        ]
    if s.underactuated_gripper:
        g = s.underactuated_gripper
        rules += [(f"underactuated_gripper.{n}", getattr(g, n) > 0, "must be positive")
                  for n in ("r_proximal_m", "r_distal_m", "tension_limit_N")]
    if s.operator:
        o = s.operator
        rules += [(f"operator.{n}", getattr(o, n) >= 0, "must not be negative")
                  for n in ("torsion_stiffness_Nm_rad", "torsion_damping_Nms_rad",
                            "force_stiffness_N_m", "force_damping_Ns_m")]
        rules.append(("operator.axis_offset_m", len(o.axis_offset_m) == 2,
                      "must have 2 entries (x, y)"))
    return rules


def replace(scenario: Scenario, **changes: object) -> Scenario:
    """A deep copy of ``scenario`` with fields replaced (the original and its nested
    configs are left untouched)."""
    return dataclasses.replace(copy.deepcopy(scenario), **changes)
