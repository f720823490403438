"""Declare ROS parameters from the project's schemas (``amb_model.schema.ParamSpec``).

Each parameter is declared once, from its spec: type, description with unit and source, range
and read_only.  Structural table parameters have no default and must come from the parameter
file (``--ros-args --params-file config/rtp1.yaml``); a missing one is reported by name.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import (
    ParameterNotDeclaredException,
    ParameterUninitializedException,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

_TYPES = {
    "double": Parameter.Type.DOUBLE,
    "integer": Parameter.Type.INTEGER,
    "bool": Parameter.Type.BOOL,
    "string": Parameter.Type.STRING,
    "double_array": Parameter.Type.DOUBLE_ARRAY,
    "integer_array": Parameter.Type.INTEGER_ARRAY,
    "string_array": Parameter.Type.STRING_ARRAY,
    "bool_array": Parameter.Type.BOOL_ARRAY,
    "double_or_double_array": Parameter.Type.DOUBLE,  # declared with dynamic typing
}


class RefusalsLogged:
    """Node mixin: parameter changes as a user expects them, and every refusal on record.

    - An integer is accepted wherever a double is meant (``ros2 param set ... mass_kg 500``),
      and integer arrays where double arrays are.
    - Every element of an array parameter is checked against its spec's range (a ROS
      descriptor's range covers only scalars).
    - Every refused change is logged with its reason and counted: ``ros2 param set`` (the
      SetParameters service), ``SetParametersAtomically`` and the node's own ``set_parameters``
      all end in ``set_parameters_atomically``; refusals by rclpy itself (wrong type, out of
      the descriptor's range, read-only, undeclared) and by the node's on-set callback alike.

    The specs come from `declare`; the node gives a ``LoopStatistics`` as ``self._stats`` and
    may override `_parameter_refused` to log more (the controller writes its event log too).
    """

    def set_parameters(self, parameter_list):
        return [self.set_parameters_atomically([p]) for p in parameter_list]

    def set_parameters_atomically(self, parameter_list) -> SetParametersResult:
        specs = getattr(self, _SPECS, {})
        parameter_list = [_coerced(specs.get(p.name), p) for p in parameter_list]
        for p in parameter_list:
            reason = _element_range_violation(specs.get(p.name), p)
            if reason:
                self._parameter_refused(parameter_list, reason)
                return SetParametersResult(successful=False, reason=reason)
        try:
            result = super().set_parameters_atomically(parameter_list)
        except ParameterNotDeclaredException as err:
            self._parameter_refused(parameter_list, f"not declared: {err}")
            raise
        if not result.successful:
            self._parameter_refused(parameter_list, result.reason)
        return result

    def _parameter_refused(self, parameter_list, reason: str) -> None:
        text = ", ".join(f"{p.name}={_plain(p.value)!r}" for p in parameter_list)
        stats = getattr(self, "_stats", None)
        if stats is not None:
            stats.count("parameter_refused")
        self.get_logger().warning(f"parameter change refused: {text}: {reason}")


_SPECS = "_amb_parameter_specs"
_DOUBLES = ("double", "double_or_double_array")


def _coerced(spec, p: Parameter) -> Parameter:
    if spec is None:
        return p
    if p.type_ == Parameter.Type.INTEGER and spec.type in _DOUBLES:
        return Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
    if p.type_ == Parameter.Type.INTEGER_ARRAY and spec.type in ("double_array",
                                                                 "double_or_double_array"):
        return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
    return p


def _element_range_violation(spec, p: Parameter) -> str:
    if spec is None or p.type_ != Parameter.Type.DOUBLE_ARRAY:
        return ""
    for k, v in enumerate(p.value):
        if (spec.min is not None and v < spec.min) or (spec.max is not None and v > spec.max):
            return (f"{p.name}[{k}] = {v!r}: expected a value in [{spec.min}, {spec.max}] "
                    f"{spec.unit}".rstrip())
    return ""


class MissingParameterError(ValueError):
    """A parameter without default was not given (params file or override)."""


def descriptor(spec) -> ParameterDescriptor:
    """ParameterDescriptor of a ParamSpec: description with unit and source, range, read_only."""
    text = spec.description
    if spec.unit:
        text += f" [{spec.unit}]"
    if getattr(spec, "source", ""):
        text += f" (source: {spec.source})"
    dynamic = spec.type == "double_or_double_array"
    desc = ParameterDescriptor(name=spec.name, type=_TYPES[spec.type].value, description=text,
                               read_only=bool(spec.read_only), dynamic_typing=dynamic)
    lo = spec.min if spec.min is not None else None
    hi = spec.max if spec.max is not None else None
    if lo is not None or hi is not None:
        if spec.type in ("double", "double_or_double_array"):
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(lo if lo is not None else -sys.float_info.max),
                to_value=float(hi if hi is not None else sys.float_info.max), step=0.0)]
        elif spec.type == "integer":
            desc.integer_range = [IntegerRange(
                from_value=int(lo if lo is not None else -(2**63)),
                to_value=int(hi if hi is not None else 2**63 - 1), step=1)]
        if lo is not None or hi is not None:
            each = " (each element)" if "array" in spec.type else ""
            desc.additional_constraints = f"range [{lo}, {hi}] {spec.unit}".rstrip() + each
    if spec.choices:
        desc.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.type == "double_or_double_array":
        desc.additional_constraints += "; one value for every DOF, or one per DOF"
    return desc


def _plain(value):
    """ROS parameter value -> plain Python (arrays as lists)."""
    if isinstance(value, (str, bool, int, float)) or value is None:
        return value
    return list(value)


def declare(node: Node, specs: Iterable) -> dict[str, object]:
    """Declare every spec on ``node``; return ``{name: value}``.

    Raises :class:`MissingParameterError` listing every parameter without default that was
    not given.
    """
    values: dict[str, object] = {}
    missing = []
    registered = node.__dict__.setdefault(_SPECS, {})
    for spec in specs:
        registered[spec.name] = spec
        default = spec.default
        if isinstance(default, tuple):
            default = list(default)
        value = default if default is not None else _TYPES[spec.type]
        param = node.declare_parameter(spec.name, value, descriptor(spec))
        try:
            values[spec.name] = _plain(param.value)
        except ParameterUninitializedException:
            missing.append(spec.name)
        else:
            if param.type_ == Parameter.Type.NOT_SET:
                missing.append(spec.name)
    if missing:
        raise MissingParameterError(
            f"{node.get_fully_qualified_name()}: parameters not set: {', '.join(missing)} "
            "(start the node with --ros-args --params-file config/rtp1.yaml)")
    return values


def values_of(parameters: Iterable[Parameter]) -> dict[str, object]:
    """``{name: plain value}`` of a list of rclpy Parameters (an on-set callback's argument)."""
    return {p.name: _plain(p.value) for p in parameters}


def declare_table(node: Node):
    """Declare every table parameter (read-only) and build the node's TableModel from them."""
    from amb_model import TableModel
    from amb_model.config import TableConfig
    from amb_model.schema import TABLE_PARAMETERS
    return TableModel(TableConfig.from_parameters(declare(node, TABLE_PARAMETERS)))
