"""Parameters of the nodes: one declared schema, read from ROS 2 parameter files.

The same YAML file configures the live nodes (``--ros-args --params-file``) and
the offline runner (``insgps replay --params``). :data:`PARAMETERS` declares
every parameter once, with its type, default, unit and description; the rclpy
nodes declare exactly these (``declare_parameter``), and :func:`load_params`
reads and validates a file offline with the same rules: unknown keys, wrong
types and non-positive noise figures are errors that name the key.

File layout (ROS 2 parameter file)::

    /**:                      # every node; or a node name such as fusion_node
      ros__parameters:
        imu.grade: industrial # dotted keys or nested mappings, as rclpy accepts
        gnss:
          lever_arm: [0.0, 0.0, 2.5]
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from insgps_ros.graph.plausibility import ALTITUDE_RANGE
from insgps_ros.nav.imu_model import GRADES, PPM, ImuErrorModel, ImuErrorStates, ImuNoise

Value = bool | int | float | str | list


class ParameterError(ValueError):
    """A parameter file or value is unusable; the message is one line naming the key."""


@dataclass(frozen=True)
class Param:
    """Declaration of one parameter.

    Attributes
    ----------
    name : str
        Dotted name.
    default : bool, int, float, str or list
        Default value; its type is the parameter's type (float accepts int).
    description : str
        One line with the unit.
    nodes : tuple of str
        Nodes that declare it.
    positive : bool
        The value must be > 0 (noise figures, times).
    choices : tuple of str
        Allowed strings, if restricted.
    dynamic : bool
        May be changed while the node runs (``ros2 param set``); the others are
        read once, at start, and are read-only.
    """

    name: str
    default: Value
    description: str
    nodes: tuple[str, ...]
    positive: bool = False
    choices: tuple[str, ...] = ()
    dynamic: bool = False

    @property
    def type_name(self) -> str:
        """``bool``, ``int``, ``float``, ``str``, ``float[]``."""
        return "float[]" if isinstance(self.default, list) else type(self.default).__name__


FUSION, INS, IMU_SIM, GPS_SIM = "fusion_node", "ins_node", "imu_sim_node", "gps_sim_node"
EST = (FUSION, INS)
ALL = (FUSION, INS, IMU_SIM, GPS_SIM)
_NOISE = tuple(ImuNoise.__dataclass_fields__)

PARAMETERS: tuple[Param, ...] = (
    Param("imu_topic", "/imu/data", "IMU input topic (sensor_msgs/Imu, REP-145)", (FUSION, INS, IMU_SIM)),
    Param("gnss_topic", "/gps/fix", "GNSS input topic (sensor_msgs/NavSatFix)", (FUSION, GPS_SIM)),
    Param(
        "imu.grade",
        "industrial",
        "noise preset (and measurement ranges): " + ", ".join(GRADES),
        EST,
        choices=GRADES,
    ),
    *(
        Param(f"imu.{name}", math.nan, f"{unit}; NaN: from imu.grade", (FUSION,), positive=True)
        for name, unit in (
            ("gyroscope_noise_density", "rad/s/sqrt(Hz)"),
            ("gyroscope_random_walk", "rad/s^2/sqrt(Hz)"),
            ("accelerometer_noise_density", "m/s^2/sqrt(Hz)"),
            ("accelerometer_random_walk", "m/s^3/sqrt(Hz)"),
            ("gyroscope_bias_sigma", "rad/s, turn-on bias 1-sigma"),
            ("accelerometer_bias_sigma", "m/s^2, turn-on bias 1-sigma"),
        )
    ),
    *(
        Param(f"imu.{name}", math.nan, f"{unit}; NaN: from imu.grade; >= 0", (FUSION,))
        for name, unit in (
            ("gyroscope_scale_sigma", "ppm, gyro scale-factor error 1-sigma (prior of its state)"),
            ("accelerometer_scale_sigma", "ppm, accelerometer scale-factor error 1-sigma"),
            ("gyroscope_bias_instability", "rad/s, Gauss-Markov in-run gyro bias 1-sigma"),
            ("accelerometer_bias_instability", "m/s^2, Gauss-Markov in-run accelerometer bias 1-sigma"),
            ("gyroscope_bias_correlation_time", "s, its correlation time; 0 or inf: random walk only"),
            ("accelerometer_bias_correlation_time", "s, its correlation time; 0 or inf: random walk only"),
            ("gyroscope_misalignment_sigma", "mrad, gyro misalignment 1-sigma (filter.gyro_misalignment)"),
        )
    ),
    *(
        Param(
            f"imu.{name}_range",
            math.nan,
            f"{unit} per axis, the sensor's measurement range: samples beyond it are dropped and counted; "
            "NaN: the imu.grade preset's (datasheet full scale)",
            EST,
            positive=True,
        )
        for name, unit in (("gyroscope", "rad/s"), ("accelerometer", "m/s^2"))
    ),
    Param(
        "platform.max_speed",
        100.0,
        "m/s, the platform's top speed over ground: faster GNSS velocities and INS states are refused",
        EST,
        True,
    ),
    Param(
        "platform.max_acceleration",
        50.0,
        "m/s^2, the platform's largest acceleration: IMU samples whose specific force exceeds gravity by "
        "more are dropped and counted",
        EST,
        True,
    ),
    Param(
        "imu.mounting_rpy",
        [0.0, 0.0, 0.0],
        "deg, roll/pitch/yaw of the IMU in base_link (REP-103)",
        (FUSION, INS),
    ),
    Param(
        "imu.gap_warning", 0.5, "s, IMU gaps longer than this are reported (and bridged)", (FUSION, INS), True
    ),
    Param(
        "imu.loop_threshold",
        2.0,
        "s, a stamp this far back restarts the filter (bag loop)",
        (FUSION, INS),
        True,
    ),
    Param(
        "gnss_velocity_topic",
        "",
        "GNSS velocity topic (ENU, m/s; type: gnss_velocity_type): the fusion's input, empty: off; "
        "gps_sim publishes the scenario's velocities on it (gnss.velocity_sigma > 0), empty: /gps/vel",
        (FUSION, GPS_SIM),
    ),
    Param(
        "gnss_velocity_type",
        "twist_with_covariance",
        "message type of gnss_velocity_topic: geometry_msgs/TwistWithCovarianceStamped or TwistStamped",
        (FUSION,),
        choices=("twist_with_covariance", "twist"),
    ),
    Param(
        "gnss.velocity_sigma",
        0.1,
        "m/s, GNSS velocity 1-sigma per axis when the message has none",
        (FUSION,),
        True,
    ),
    Param("gnss.lever_arm", [0.0, 0.0, 0.0], "m, IMU origin -> antenna, body FLU", (FUSION,)),
    Param(
        "gnss.default_sigma_h", 2.5, "m, horizontal 1-sigma when the fix has no covariance", (FUSION,), True
    ),
    Param("gnss.default_sigma_v", 5.0, "m, vertical 1-sigma when the fix has no covariance", (FUSION,), True),
    Param("gnss.sigma_floor", 0.05, "m, lower bound of the white fix sigma per axis", (FUSION,), True),
    Param("gnss.correlated_sigma_h", 0.5, "m, Gauss-Markov part of the fix error; 0: white", (FUSION,)),
    Param("gnss.correlated_sigma_v", 1.0, "m, Gauss-Markov part of the fix error, up", (FUSION,)),
    Param("gnss.correlation_time", 60.0, "s, correlation time of the GNSS error", (FUSION,), True),
    Param(
        "gnss.gate_probability", 0.9999, "chi-square acceptance probability of the fix gate", (FUSION,), True
    ),
    Param(
        "gnss.reinit_after",
        10.0,
        "s of gate rejections after which position, velocity and attitude are re-initialised on GNSS",
        (FUSION,),
        True,
    ),
    Param(
        "gnss.jump_reinit_after",
        60.0,
        "s of gate rejections after a fix jump (receiver fault) before the filter re-initialises on GNSS",
        (FUSION,),
        True,
    ),
    Param(
        "datum",
        [],
        "[lat_deg, lon_deg, alt_m] (WGS-84, ellipsoidal) of the map origin; empty: the first valid fix",
        (FUSION, IMU_SIM),
        dynamic=True,
    ),
    Param("initial_heading", math.nan, "deg, true heading clockwise from North; NaN: unknown", (FUSION,)),
    Param("init.heading_sigma", 2.0, "deg, 1-sigma of initial_heading", (FUSION,), True),
    Param("init.tilt_sigma", 0.02, "deg, roll/pitch 1-sigma besides the accel-bias part", (FUSION,), True),
    Param("init.velocity_sigma", 0.5, "m/s, initial velocity 1-sigma (start at rest)", (FUSION,), True),
    Param(
        "init.imu_heading_sigma",
        5.0,
        "deg, 1-sigma of a heading from the IMU driver's orientation",
        (FUSION,),
        True,
    ),
    Param(
        "init.use_imu_orientation",
        True,
        "take the heading from the IMU driver's orientation if given",
        (FUSION,),
    ),
    Param("init.min_speed", 2.0, "m/s, speed over ground for the GNSS-course heading", (FUSION,), True),
    Param(
        "init.course_window", 60.0, "s, longest window of fixes for the GNSS-track heading", (FUSION,), True
    ),
    Param("init.max_heading_sigma", 5.0, "deg, wait for a GNSS-course heading this good", (FUSION,), True),
    Param("init.course_sigma", 2.0, "deg, heading minus course (crab angle) 1-sigma", (FUSION,), True),
    Param("init.levelling_time", 5.0, "s, accelerometer averaging window of the levelling", (FUSION,), True),
    Param(
        "filter.propagation_interval", 0.1, "s between covariance propagations; 0: every sample", (FUSION,)
    ),
    Param(
        "filter.scale_factors",
        True,
        "estimate gyro and accelerometer scale factors (21 INS states) where the imu.grade preset says the "
        "sensor needs them (consumer) or imu.*_scale_sigma is given > 0; false: 15 states; scale estimates "
        "go to the INS on /ins/imu_scale",
        (FUSION,),
    ),
    Param(
        "filter.bias_states",
        True,
        "carry the Gauss-Markov bias instability as six states of their own (exact discretisation) "
        "where the imu.grade preset says so (consumer) or imu.*_bias_instability is given > 0; false: "
        "as extra random-walk noise of the biases",
        (FUSION,),
    ),
    Param(
        "filter.gyro_misalignment",
        False,
        "also estimate the six gyro misalignments (27 INS states; with the scale factors; "
        "ins.mode internal only)",
        (FUSION,),
    ),
    Param(
        "constraints.nonholonomic",
        False,
        "non-holonomic constraint: the lateral and vertical velocity of constraints.lever_arm are near zero "
        "(a ground vehicle; a vessel with loose sigmas), fused at constraints.rate while moving",
        (FUSION,),
    ),
    Param(
        "constraints.lateral_sigma",
        0.1,
        "m/s, 1-sigma of the constrained point's lateral velocity (vehicle ~0.05-0.1, vessel sway ~0.5)",
        (FUSION,),
        True,
    ),
    Param(
        "constraints.vertical_sigma",
        0.1,
        "m/s, 1-sigma of its vertical velocity (vehicle ~0.05-0.1, vessel heave ~0.5)",
        (FUSION,),
        True,
    ),
    Param(
        "constraints.lever_arm",
        [0.0, 0.0, 0.0],
        "m, body FLU: IMU origin to the constrained point (rear axle, pivot point)",
        (FUSION,),
    ),
    Param(
        "constraints.current_time",
        0.0,
        "s: a vessel in a current: while GNSS is fused the water current is estimated (least squares "
        "across the keel, forgetting over this time) and the constraint, on the velocity through the "
        "water, waits for an outage; 0: no current, the constraint always (a ground vehicle)",
        (FUSION,),
    ),
    Param(
        "constraints.min_speed",
        0.3,
        "m/s, the non-holonomic constraint only above this forward speed (a turn on the spot slides)",
        (FUSION,),
        True,
    ),
    Param(
        "constraints.zero_velocity",
        False,
        "zero-velocity and zero-rate updates while the IMU detects rest (moored, parked)",
        (FUSION,),
    ),
    Param("constraints.zero_velocity_sigma", 0.02, "m/s, 1-sigma of the velocity at rest", (FUSION,), True),
    Param("constraints.zero_rate_sigma", 1.0e-3, "rad/s, 1-sigma of the rate at rest", (FUSION,), True),
    Param(
        "constraints.rest_accel_std",
        0.05,
        "m/s^2: at rest the std of |f| over constraints.rest_window stays below this",
        (FUSION,),
        True,
    ),
    Param(
        "constraints.rest_rate",
        0.02,
        "rad/s: at rest |w| stays below this over constraints.rest_window",
        (FUSION,),
        True,
    ),
    Param("constraints.rest_window", 1.0, "s, window of the rest detector", (FUSION,), True),
    Param(
        "constraints.rest_max_speed",
        0.3,
        "m/s: at rest the filter's speed is below this too (an IMU cannot tell rest from a steady cruise)",
        (FUSION,),
        True,
    ),
    Param("constraints.rate", 2.0, "Hz, rate of the constraint updates", (FUSION,), True),
    Param(
        "ins.mode",
        "external",
        "external: use ins_node via /ins/odom; internal: in-process",
        (FUSION,),
        choices=("external", "internal"),
    ),
    Param("ins.buffer_length", 5.0, "s, IMU history kept to re-integrate after a correction", EST, True),
    Param(
        "ins.free", False, "free INS: ignore /ins/reset and /ins/imu_bias (the /ins_free instance)", (INS,)
    ),
    Param("ins.timeout", 3.0, "s without /ins/odom before fusion reports it missing", (FUSION,), True),
    Param(
        "publish_tf",
        False,
        "map -> odom -> base_link on /tf (tf2_msgs/TFMessage; also in the replay's output bag)",
        (FUSION,),
    ),
    Param(
        "output.rate",
        0.0,
        "Hz, rate of /odometry/filtered, /gps/filtered and /tf (the first IMU sample of each 1/rate s "
        "interval); 0: every IMU sample",
        (FUSION,),
    ),
    Param("map_frame", "map", "frame of the /odometry/filtered pose (ENU at the datum)", (FUSION,)),
    Param(
        "odom_frame",
        "odom",
        "frame between map and base_frame on /tf (REP-105): continuous, drifts",
        (FUSION,),
    ),
    Param(
        "base_frame",
        "base_link",
        "body frame (REP-103 FLU, origin at the IMU): child of /odometry/filtered and /ins/odom",
        EST,
    ),
    Param("diagnostics_period", 1.0, "s between /diagnostics messages", (FUSION,), True),
    Param(
        "spin_period",
        0.02,
        "s, the node wakes at most once per spin_period and takes every message queued meanwhile (less "
        "CPU per message, up to spin_period more latency); 0: wake for every message",
        EST,
    ),
    Param("scenario", "harbour_patrol", "simulated scenario (config/scenarios)", (IMU_SIM, GPS_SIM)),
    Param("seed", 0, "random seed of the simulated sensor errors", (IMU_SIM, GPS_SIM)),
    Param(
        "sim.start_time",
        math.nan,
        "s, stamp of scenario time zero; NaN: imu_sim_node's clock at its start, on /sim/start_time",
        (IMU_SIM, GPS_SIM),
    ),
    Param(
        "sim.wait_for_subscribers",
        1,
        "the scenario starts once /imu/data has this many subscribers (and 1 s more)",
        (IMU_SIM,),
    ),
    Param(
        "sim.rate",
        0.0,
        "x real time: imu_sim_node publishes /clock at this rate (run every node with use_sim_time); "
        "0: follow the node clock",
        (IMU_SIM,),
    ),
)
_BY_NAME = {p.name: p for p in PARAMETERS}
#: Figures that may be 0 (or inf), not negative.
_NON_NEGATIVE = tuple(
    f"imu.{s}_{k}"
    for s in ("gyroscope", "accelerometer")
    for k in ("scale_sigma", "bias_instability", "bias_correlation_time", "misalignment_sigma")
)
#: Accepted in files but owned by ROS itself.
ROS_BUILTIN = ("use_sim_time",)


def declared(node: str) -> tuple[Param, ...]:
    """The parameters a node declares."""
    return tuple(p for p in PARAMETERS if node in p.nodes)


def flatten(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings to dotted keys (``{imu: {grade: x}}`` -> ``{"imu.grade": x}``)."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def check_value(name: str, value: Any) -> Value:
    """Validate one value against its declaration; returns it with int promoted to float."""
    p = _BY_NAME.get(name)
    if p is None:
        raise ParameterError(f"unknown parameter {name!r}")
    d = p.default
    if isinstance(d, bool):
        ok = isinstance(value, bool)
    elif isinstance(d, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(d, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(d, str):
        ok = isinstance(value, str)
    else:
        ok = isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        )
        value = [float(v) for v in value] if ok else value
    if not ok:
        raise ParameterError(f"parameter {name!r} must be {p.type_name}, got {value!r}")
    if p.positive and isinstance(value, float) and not math.isnan(value) and not value > 0.0:
        raise ParameterError(f"parameter {name!r} must be > 0, got {value!r}")
    if p.choices and value not in p.choices:
        raise ParameterError(f"parameter {name!r} must be one of {', '.join(p.choices)}, got {value!r}")
    if name in _NON_NEGATIVE and isinstance(value, float) and not (math.isnan(value) or value >= 0.0):
        raise ParameterError(f"parameter {name!r} must be >= 0 (NaN: from imu.grade), got {value!r}")
    if name in ("gnss.lever_arm", "imu.mounting_rpy", "constraints.lever_arm") and len(value) != 3:
        raise ParameterError(f"parameter {name!r} must have 3 elements [x, y, z], got {value!r}")
    if name == "constraints.current_time" and not value >= 0.0:
        raise ParameterError(f"parameter {name!r} must be >= 0 (0: constrain to zero), got {value!r}")
    if name == "output.rate" and not value >= 0.0:
        raise ParameterError(f"parameter {name!r} must be >= 0 (0: every IMU sample), got {value!r}")
    if name == "spin_period" and not 0.0 <= value <= 1.0:
        raise ParameterError(f"parameter {name!r} must be in [0, 1] s (0: every message), got {value!r}")
    if name == "sim.rate" and not value >= 0.0:
        raise ParameterError(f"parameter {name!r} must be >= 0 (0: follow the node clock), got {value!r}")
    if name == "datum" and (
        len(value) not in (0, 3)
        or (
            value
            and not (
                abs(value[0]) <= 90.0
                and abs(value[1]) <= 180.0
                and ALTITUDE_RANGE[0] <= value[2] <= ALTITUDE_RANGE[1]
            )
        )
    ):
        raise ParameterError(
            f"parameter {name!r} must be [] or [lat_deg, lon_deg, alt_m] (|lat| <= 90, |lon| <= 180, alt in "
            f"[{ALTITUDE_RANGE[0]:g}, {ALTITUDE_RANGE[1]:g}] m), got {value!r}"
        )
    return value


def parse(mapping: Mapping[str, Any]) -> dict[str, Value]:
    """Defaults overridden by ``mapping`` (nested or dotted keys), validated."""
    values: dict[str, Value] = {p.name: p.default for p in PARAMETERS}
    for name, value in flatten(mapping).items():
        if name in ROS_BUILTIN:
            continue
        values[name] = check_value(name, value)
    return values


def load_params(path: str | Path | None, node: str = FUSION) -> dict[str, Value]:
    """Read a ROS 2 parameter file for ``node`` (``/**`` and the node's own section).

    Parameters
    ----------
    path : str or Path or None
        The YAML file; None gives the defaults.
    node : str
        Node name whose section applies besides ``/**``.

    Raises
    ------
    ParameterError
        Unreadable file, unknown key, wrong type, invalid value.
    """
    if path is None:
        return parse({})
    path = Path(path)
    try:
        doc = read_yaml(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ParameterError(f"cannot read parameter file {path}: {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, Mapping):
        raise ParameterError(f"{path}: not a ROS 2 parameter file (expected '/**: ros__parameters: ...')")
    merged: dict[str, Any] = {}
    for section, body in doc.items():
        if not isinstance(body, Mapping) or "ros__parameters" not in body:
            raise ParameterError(f"{path}: section {section!r} has no 'ros__parameters'")
        if section in ("/**", node, f"/{node}") or str(section).endswith(f"/{node}"):
            merged.update(flatten(body["ros__parameters"]))
    return parse(merged)


# ------------------------------------------------------------------ YAML as rcl reads it

#: Plain scalars rcl reads as booleans (rcl_yaml_param_parser); PyYAML (YAML 1.1) lacks y/n.
_RCL_TRUE = frozenset({"Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"})
_RCL_FALSE = frozenset({"N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF"})
#: ``strtol(s, NULL, 0)`` consuming the whole text: decimal, hex (0x) or octal (leading 0).
_RCL_INT = re.compile(r"[+-]?(?:0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)")
#: ``strtod`` consuming the whole text: decimal (``1e-4``, ``.5``, ``5.``), hex floats, inf and nan,
#: and YAML's ``.inf`` / ``.nan``.
_RCL_FLOAT = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
    r"|0[xX](?:[0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)(?:[pP][+-]?[0-9]+)?"
    r"|(?i:inf|infinity|nan)|\.(?:inf|Inf|INF|nan|NaN|NAN))"
)
_PLAIN = "tag:insgps_ros,2025:rcl-plain"


def rcl_scalar(text: str) -> bool | int | float | str | None:
    """A plain (unquoted, untagged) YAML scalar typed the way rcl types it.

    rcl (``rcl_yaml_param_parser``) tries, in order: the boolean words
    (:data:`_RCL_TRUE`, :data:`_RCL_FALSE`), an integer (C ``strtol``, base
    0), a double (C ``strtod``), else a string. So ``1e-4`` is a double (PyYAML,
    YAML 1.1, makes it a string), ``~`` and ``null`` are strings, ``010`` is 8 and
    ``1_000`` is a string. An empty value is None (no value).
    """
    s = text.strip()
    if not s:
        return None
    if s in _RCL_TRUE:
        return True
    if s in _RCL_FALSE:
        return False
    if _RCL_INT.fullmatch(s):
        body = s.lstrip("+-")
        sign = -1 if s.startswith("-") else 1
        if body[:2] in ("0x", "0X"):
            return sign * int(body[2:], 16)
        return sign * int(body, 8 if len(body) > 1 and body[0] == "0" else 10)
    if _RCL_FLOAT.fullmatch(s):
        body = s.lstrip("+-").lower()
        sign = -1.0 if s.startswith("-") else 1.0
        if body.startswith("0x"):
            return float.fromhex(s)
        if body.lstrip(".") in ("inf", "infinity"):
            return sign * math.inf
        if body.lstrip(".") == "nan":
            return math.nan
        return float(s)
    return s


class RclLoader(yaml.SafeLoader):
    """PyYAML's safe loader with plain scalars typed as rcl types them (:func:`rcl_scalar`).

    Quoted scalars stay strings and explicit tags (``!!str``) keep their meaning.
    """

    def resolve(self, kind: Any, value: Any, implicit: Any) -> Any:
        if kind is yaml.ScalarNode and implicit[0]:
            return _PLAIN
        return super().resolve(kind, value, implicit)


RclLoader.add_constructor(_PLAIN, lambda loader, node: rcl_scalar(node.value))


def read_yaml(text: str) -> Any:
    """A ROS 2 parameter file's YAML, read with rcl's typing (:class:`RclLoader`).

    The offline runner, ``bringup`` and the report read parameter files with
    this, so a file means the same in every host as for ``--params-file``.
    """
    return yaml.load(text, Loader=RclLoader)


# ------------------------------------------------------------------ documentation

#: Short node names for the table.
_SHORT = {FUSION: "fusion", INS: "ins", IMU_SIM: "imu_sim", GPS_SIM: "gps_sim"}


def _default_text(p: Param) -> str:
    d = p.default
    if isinstance(d, bool):
        return f"`{str(d).lower()}`"
    if isinstance(d, float) and math.isnan(d):
        return "NaN"
    if isinstance(d, list):
        return "`[" + ", ".join(f"{v:g}" for v in d) + "]`"
    if isinstance(d, str):
        return f"`{d}`" if d else "`''`"
    return f"`{d:g}`" if isinstance(d, float) else f"`{d}`"


def markdown_table() -> str:
    """The README's parameter table, generated from :data:`PARAMETERS` (one row per parameter).

    ``python -m insgps_ros.graph.params --markdown`` prints it; a test holds the
    README to it.
    """
    rows = [
        "| name | type | default | unit and meaning | nodes |",
        "|---|---|---|---|---|",
    ]
    for p in PARAMETERS:
        meaning = p.description.replace("|", "\\|")
        if p.choices and not all(c in p.description for c in p.choices):
            meaning += f" (one of: {', '.join(p.choices)})"
        if p.positive:
            meaning += "; > 0"
        if p.dynamic:
            meaning += "; settable at run time (`ros2 param set`)"
        nodes = ", ".join(_SHORT[n] for n in p.nodes)
        rows.append(f"| `{p.name}` | {p.type_name} | {_default_text(p)} | {meaning} | {nodes} |")
    return "\n".join(rows) + "\n"


def imu_noise(values: Mapping[str, Value]) -> ImuNoise:
    """IMU noise figures: the ``imu.grade`` preset, overridden by explicit ``imu.*`` values."""
    preset = ImuErrorModel.preset(str(values["imu.grade"])).noise
    figures = {}
    for name in _NOISE:
        v = values.get(f"imu.{name}", math.nan)
        figures[name] = getattr(preset, name) if isinstance(v, float) and math.isnan(v) else float(v)
    return ImuNoise(**figures)


def imu_error_states(values: Mapping[str, Value]) -> ImuErrorStates:
    """Scale-factor states and bias instability: the ``imu.grade`` preset, overridden by ``imu.*`` values.

    Scale factors are estimated when ``filter.scale_factors`` is true and either
    the preset says so or an ``imu.*_scale_sigma`` is given (> 0). Likewise the
    Gauss-Markov bias states, with ``filter.bias_states`` and an
    ``imu.*_bias_instability`` given (> 0).
    """
    preset = ImuErrorStates.preset(str(values["imu.grade"]))

    def pick(name: str, default: float, factor: float = 1.0) -> tuple[float, bool]:
        v = values.get(f"imu.{name}", math.nan)
        return (default, False) if isinstance(v, float) and math.isnan(v) else (float(v) * factor, True)

    sa, sa_given = pick("accelerometer_scale_sigma", preset.accelerometer_scale_sigma, PPM)
    sg, sg_given = pick("gyroscope_scale_sigma", preset.gyroscope_scale_sigma, PPM)
    ba, ba_given = pick("accelerometer_bias_instability", preset.accelerometer_bias_instability)
    bg, bg_given = pick("gyroscope_bias_instability", preset.gyroscope_bias_instability)
    ta, _ = pick("accelerometer_bias_correlation_time", preset.accelerometer_bias_correlation_time)
    tg, _ = pick("gyroscope_bias_correlation_time", preset.gyroscope_bias_correlation_time)
    mg, _ = pick("gyroscope_misalignment_sigma", preset.gyroscope_misalignment_sigma, 1e-3)
    wanted = bool(values.get("filter.scale_factors", True))
    given = (sa_given and sa > 0.0) or (sg_given and sg > 0.0)
    return ImuErrorStates(
        scale_factors=wanted and (preset.scale_factors or given),
        accelerometer_scale_sigma=sa,
        gyroscope_scale_sigma=sg,
        accelerometer_bias_instability=ba,
        gyroscope_bias_instability=bg,
        accelerometer_bias_correlation_time=ta if ta > 0.0 else math.inf,
        gyroscope_bias_correlation_time=tg if tg > 0.0 else math.inf,
        gyro_misalignment=bool(values.get("filter.gyro_misalignment", False)) or preset.gyro_misalignment,
        gyroscope_misalignment_sigma=mg,
        bias_states=bool(values.get("filter.bias_states", True))
        and (preset.bias_states or (ba_given and ba > 0.0) or (bg_given and bg > 0.0)),
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m insgps_ros.graph.params --markdown``: print the parameter table."""
    args = sys.argv[1:] if argv is None else argv
    if args != ["--markdown"]:
        print("usage: python -m insgps_ros.graph.params --markdown", file=sys.stderr)
        return 2
    sys.stdout.write(markdown_table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
