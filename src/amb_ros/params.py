"""Declare ROS parameters from the project's schemas (``amb_model.schema.ParamSpec``).

Each parameter is declared once, from its spec: type, description with unit and source, range
and read_only.  Structural table parameters have no default and must come from the parameter
file (``--ros-args --params-file config/rtp1.yaml``); a missing one is reported by name.
"""

from __future__ import annotations

import math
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
    - A number that arrives as text is read as the number it spells where a double is meant:
      ``ros2 param set`` and ``ros2 param load`` turn their text into a value by YAML 1.1,
      which reads ``1e-06`` (Python's own spelling of 0.000001, so also ``ros2 param dump``'s)
      as a string, and a list of such numbers as a string array or a string.  An empty list
      (which they send as a bool array) is an empty array of the parameter's own type.
    - Every element of an array parameter is checked against its spec's range (a ROS
      descriptor's range covers only scalars).
    - A read-only (start-up) parameter set to the value it already has is accepted and changes
      nothing, so that ``ros2 param load`` of a ``ros2 param dump`` succeeds for every
      parameter; any other value is refused with the reason and the value in force (it is set
      at start-up: the params file or ``--ros-args -p``).  ``ros2 param describe`` still shows
      it read-only.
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
        changes = []
        for p in parameter_list:
            reason = _element_range_violation(specs.get(p.name), p)
            if not reason and self._read_only(p.name):
                current = self.get_parameter(p.name)
                if _same_value(current, p):
                    continue  # a start-up parameter set to the value it has: nothing to do
                reason = (f"{p.name} is read-only: it is set at start-up (params file or "
                          f"--ros-args -p) and is {_plain(current.value)!r}; restart the node "
                          "to change it")
            if reason:
                self._parameter_refused(parameter_list, reason)
                return SetParametersResult(successful=False, reason=reason)
            changes.append(p)
        if not changes:
            return SetParametersResult(successful=True, reason=_UNCHANGED)
        try:
            result = super().set_parameters_atomically(changes)
        except ParameterNotDeclaredException as err:
            self._parameter_refused(parameter_list, f"not declared: {err}")
            raise
        if not result.successful:
            self._parameter_refused(parameter_list, result.reason)
        return result

    def _read_only(self, name: str) -> bool:
        return self.has_parameter(name) and self.describe_parameter(name).read_only

    def _parameter_refused(self, parameter_list, reason: str) -> None:
        text = ", ".join(f"{p.name}={_plain(p.value)!r}" for p in parameter_list)
        stats = getattr(self, "_stats", None)
        if stats is not None:
            stats.count("parameter_refused")
        self.get_logger().warning(f"parameter change refused: {text}: {reason}")


_SPECS = "_amb_parameter_specs"
_DOUBLES = ("double", "double_or_double_array")


_UNCHANGED = "unchanged: read-only, set at start-up, and already this value"
_ARRAYS = (Parameter.Type.BYTE_ARRAY, Parameter.Type.BOOL_ARRAY, Parameter.Type.INTEGER_ARRAY,
           Parameter.Type.DOUBLE_ARRAY, Parameter.Type.STRING_ARRAY)


def _coerced(spec, p: Parameter) -> Parameter:
    """``p`` as the type its spec means, where it spells a value of that type (see above)."""
    if spec is None:
        return p
    double_array = spec.type in ("double_array", "double_or_double_array")
    if p.type_ in _ARRAYS and len(p.value) == 0 and spec.type.endswith("array"):
        return Parameter(p.name, _TYPES[spec.type if spec.type != "double_or_double_array"
                                        else "double_array"], [])
    if p.type_ == Parameter.Type.INTEGER and spec.type in _DOUBLES:
        return Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
    if p.type_ == Parameter.Type.INTEGER_ARRAY and double_array:
        return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
    if p.type_ == Parameter.Type.STRING_ARRAY and double_array:
        numbers = _numbers(p.value)
        if numbers is not None:
            return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, numbers)
    if p.type_ == Parameter.Type.STRING:
        text = p.value.strip()
        if spec.type in _DOUBLES and _numbers([text]) is not None:
            return Parameter(p.name, Parameter.Type.DOUBLE, float(text))
        if double_array and text.startswith("[") and text.endswith("]"):
            numbers = _numbers(text[1:-1].split(",")) if text[1:-1].strip() else []
            if numbers is not None:
                return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, numbers)
    return p


def _numbers(texts) -> list[float] | None:
    """The floats that ``texts`` spell (``1e-06``, ``-2``, ``.inf``), or None."""
    out = []
    for text in texts:
        text = text.strip().lower()
        text = {".inf": "inf", "+.inf": "inf", "-.inf": "-inf", ".nan": "nan"}.get(text, text)
        if not text or "_" in text:
            return None
        try:
            out.append(float(text))
        except ValueError:
            return None
    return out


def _same_value(current: Parameter, new: Parameter) -> bool:
    """Whether ``new`` holds the value ``current`` has (NaN equal to NaN, empty to empty)."""
    a, b = _plain(current.value), _plain(new.value)
    if isinstance(a, list) and isinstance(b, list) and not a and not b:
        return True
    if current.type_ != new.type_:
        return False
    if isinstance(a, list):
        return len(a) == len(b) and all(_same_scalar(x, y) for x, y in zip(a, b))
    return _same_scalar(a, b)


def _same_scalar(x, y) -> bool:
    return x == y or (isinstance(x, float) and isinstance(y, float)
                      and math.isnan(x) and math.isnan(y))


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
