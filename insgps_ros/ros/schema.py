"""The ROS side of the parameter schema, without rclpy (so it is testable anywhere).

:mod:`insgps_ros.graph.params` declares every parameter once. This module
turns a node's declarations into what ``rclpy`` needs (the parameter type and
the descriptor text) and turns what ``rclpy`` hands back into validated plain
values, with the same rules as the offline reader (:func:`params.check_value`):

* a float parameter accepts an integer (``gnss.default_sigma_h: 3``), as the
  offline runner does; rclpy alone would reject it as ``INTEGER``;
* ``datum`` defaults to ``[]``, from which rclpy cannot infer a type (it would
  guess ``BYTE_ARRAY``): such parameters are declared by type, uninitialised;
* a key in a parameter file that no node of the package declares is an error
  that names it (rclpy alone ignores unused overrides silently).

:mod:`insgps_ros.ros.common` does the rclpy calls.
"""

from __future__ import annotations

import array
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from insgps_ros.graph import params
from insgps_ros.graph.params import Param, ParameterError, Value

#: ``rclpy.parameter.Parameter.Type`` member names by schema type name.
ROS_TYPE = {"bool": "BOOL", "int": "INTEGER", "float": "DOUBLE", "str": "STRING", "float[]": "DOUBLE_ARRAY"}
#: Parameters that rclpy declares itself on every node (accepted in files, never ours to declare).
ROS_OWNED = ("use_sim_time", "start_type_description_service", "start_parameter_event_publisher")
#: Prefixes of parameters rclpy declares for QoS overrides.
ROS_OWNED_PREFIXES = ("qos_overrides.",)


@dataclass(frozen=True)
class Spec:
    """How one schema parameter is declared with rclpy.

    Attributes
    ----------
    name : str
        Dotted parameter name.
    ros_type : str
        ``rclpy.parameter.Parameter.Type`` member name (``DOUBLE``, ``DOUBLE_ARRAY`` ...).
    default : bool, int, float, str or list
        The schema default.
    by_type : bool
        Declare with the type only (the default is an empty list); read back
        with the default when no override set it.
    description : str
        ``ParameterDescriptor.description``: the schema's text and type.
    constraints : str
        ``ParameterDescriptor.additional_constraints``: choices, ``> 0``, lengths.
    read_only : bool
        ``ParameterDescriptor.read_only``: all but the schema's ``dynamic`` parameters.
    """

    name: str
    ros_type: str
    default: Value
    by_type: bool
    description: str
    constraints: str
    read_only: bool = True


def _constraints(p: Param) -> str:
    parts = []
    if p.choices:
        parts.append("one of: " + ", ".join(p.choices))
    if p.positive:
        parts.append("> 0 (NaN: unset)" if isinstance(p.default, float) and math.isnan(p.default) else "> 0")
    if p.name in ("gnss.lever_arm", "imu.mounting_rpy"):
        parts.append("3 elements")
    if p.name == "datum":
        parts.append("[] or 3 elements [lat_deg, lon_deg, alt_m]")
    return "; ".join(parts)


def _spec(p: Param) -> Spec:
    by_type = isinstance(p.default, list) and not p.default
    # A by-type parameter is given its empty default after the declaration (rclpy cannot declare
    # an empty DOUBLE_ARRAY), which a read-only descriptor would refuse.
    assert p.dynamic or not by_type, f"{p.name}: an empty-list default needs dynamic=True"
    return Spec(
        name=p.name,
        ros_type=ROS_TYPE[p.type_name],
        default=list(p.default) if isinstance(p.default, list) else p.default,
        by_type=by_type,
        description=f"{p.description} [{p.type_name}]",
        constraints=_constraints(p),
        read_only=not p.dynamic,
    )


def specs(node_name: str) -> tuple[Spec, ...]:
    """The declarations of node ``node_name``: exactly ``params.declared(node_name)``, in order.

    Raises
    ------
    ValueError
        If the node declares nothing (a misspelt node name).
    """
    declared = params.declared(node_name)
    if not declared:
        raise ValueError(f"no parameters are declared for node {node_name!r}")
    return tuple(_spec(p) for p in declared)


def spec_of(name: str) -> Spec | None:
    """The declaration of ``name`` (for whichever node declares it), or None if none does."""
    for p in params.PARAMETERS:
        if p.name == name:
            return _spec(p)
    return None


def promote(spec: Spec, value: Any) -> Any:
    """An override value fitted to ``spec``'s ROS type where the offline rules accept it, else unchanged.

    Integers become floats for ``DOUBLE``, lists of numbers become lists of
    floats for ``DOUBLE_ARRAY`` (rclpy reads ``[59, 10, 0]`` as ``INTEGER_ARRAY``);
    anything else is returned as is, for rclpy / :func:`read` to reject.
    """
    if spec.ros_type == "DOUBLE" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if spec.ros_type == "DOUBLE_ARRAY" and isinstance(value, (list, tuple, array.array)):
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            return [float(v) for v in value]
    return value


def plain(value: Any) -> Any:
    """A value as rclpy returns it, made plain: ``array.array`` and tuples become lists."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    return value


def read(node_name: str, raw: Mapping[str, Any]) -> dict[str, Value]:
    """Validated values of every schema parameter: defaults, overridden by this node's ``raw`` values.

    Parameters
    ----------
    node_name : str
        The node whose declarations ``raw`` holds.
    raw : mapping
        Declared name -> value as rclpy returns it (``None`` for an uninitialised
        by-type parameter: its default applies).

    Raises
    ------
    ParameterError
        One line naming the key (unknown key, wrong type, invalid value).
    """
    values: dict[str, Value] = {p.name: p.default for p in params.PARAMETERS}
    for spec in specs(node_name):
        value = raw.get(spec.name)
        values[spec.name] = params.check_value(spec.name, spec.default if value is None else plain(value))
    return values


def is_ros_owned(name: str) -> bool:
    """True for a parameter that rclpy itself declares (``use_sim_time``, QoS overrides ...)."""
    return name in ROS_OWNED or name.startswith(ROS_OWNED_PREFIXES)


def unknown(names: Iterable[str]) -> list[str]:
    """The names (of parameter overrides) that neither this package nor rclpy declares."""
    ours = {p.name for p in params.PARAMETERS}
    return sorted(n for n in names if n not in ours and not is_ros_owned(n))


def check_others(node_name: str, overrides: Mapping[str, Any]) -> None:
    """Validate the overrides of package parameters that ``node_name`` does not declare.

    A ``/**`` file (or ``-p``) gives every node every key; a node ignores those
    it does not declare, but a bad value is an error in every node it reaches,
    with the same message (``ins_node -p gnss.lever_arm:=[1.0]`` fails as
    ``fusion_node`` does).

    Parameters
    ----------
    node_name : str
        The node.
    overrides : mapping
        Name -> value as rclpy holds it (plain values or arrays); ROS-owned and
        unknown names are skipped (:func:`check_known` reports the unknown ones).

    Raises
    ------
    ParameterError
        One line naming the key.
    """
    mine = {p.name for p in params.declared(node_name)}
    for name, value in overrides.items():
        spec = spec_of(name)
        if spec is None or name in mine or value is None:
            continue
        if spec.by_type and isinstance(value, (list, tuple, array.array)) and not len(value):
            continue
        params.check_value(name, plain(promote(spec, value)))


def check_known(names: Iterable[str]) -> None:
    """Raise :class:`ParameterError` naming the first unknown parameter of ``names``."""
    bad = unknown(names)
    if bad:
        more = f" (and {len(bad) - 1} more: {', '.join(bad[1:])})" if len(bad) > 1 else ""
        raise ParameterError(f"unknown parameter {bad[0]!r}{more}")


def as_float(values: Mapping[str, Value], name: str) -> float:
    """``values[name]`` as a float (``params.Value`` is a union; the value was validated)."""
    v = values[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"parameter {name!r} is not a float: {v!r}")
    return float(v)


def as_int(values: Mapping[str, Value], name: str) -> int:
    """``values[name]`` as an int."""
    v = values[name]
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"parameter {name!r} is not an int: {v!r}")
    return v


def as_str(values: Mapping[str, Value], name: str) -> str:
    """``values[name]`` as a str."""
    v = values[name]
    if not isinstance(v, str):
        raise TypeError(f"parameter {name!r} is not a str: {v!r}")
    return v


def as_bool(values: Mapping[str, Value], name: str) -> bool:
    """``values[name]`` as a bool."""
    v = values[name]
    if not isinstance(v, bool):
        raise TypeError(f"parameter {name!r} is not a bool: {v!r}")
    return v
