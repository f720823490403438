"""Table configuration: ROS 2 parameter files without rclpy, and validation against the schema.

A parameter file looks like::

    /**:
      ros__parameters:
        table:
          rotor:
            mass_kg: 1867.0

:func:`load_parameters` flattens it to ``{"table.rotor.mass_kg": 1867.0}``;
:meth:`TableConfig.from_parameters` validates such a mapping (from a file or from a node's declared
parameters) against :data:`amb_model.schema.TABLE_PARAMETERS`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import yaml

from .schema import TABLE_PARAMETERS, TABLE_PARAMETERS_BY_NAME, ParamSpec

TABLE_PREFIX = "table."


class ConfigError(ValueError):
    """A table parameter is missing, unknown, of the wrong type, out of range or inconsistent.

    Attributes ``parameter``, ``expected`` and ``got`` hold the parts of the message.
    """

    def __init__(self, parameter: str, expected: str, got: Any) -> None:
        self.parameter = parameter
        self.expected = expected
        self.got = got
        super().__init__(f"{parameter}: expected {expected}, got {got!r}")


def _flatten(tree: Mapping[str, Any], prefix: str, out: dict[str, object]) -> None:
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            _flatten(value, name + ".", out)
        else:
            out[name] = value


def load_parameters(path: str | Path, node: str = "/**") -> dict[str, object]:
    """Flat ``{dotted name: value}`` of a ROS 2 parameter file.

    Parameters
    ----------
    path : str or Path
        YAML file ``{node_key: {"ros__parameters": {...}}}``.
    node : str
        Section to read: ``"/**"`` (the wildcard section) or a fully qualified node name, whose
        section is merged over the wildcard one (as ROS does).
    """
    with open(path, encoding="utf-8") as stream:
        document = yaml.safe_load(stream)
    if not isinstance(document, Mapping):
        raise ConfigError(str(path), "a mapping of node names to {ros__parameters: ...}",
                          type(document).__name__)
    sections = ["/**"] if node == "/**" else ["/**", node]
    params: dict[str, object] = {}
    found = False
    for key in sections:
        section = document.get(key)
        if section is None:
            continue
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            raise ConfigError(f"{path}: {key}", "a mapping with key 'ros__parameters'", section)
        _flatten(section["ros__parameters"] or {}, "", params)
        found = True
    if not found:
        raise ConfigError(str(path), f"a section {' or '.join(sections)}", list(document))
    return params


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_))


def _convert(spec: ParamSpec, value: object) -> object:
    """Validated, immutable value of one parameter (floats, ints, str, tuples)."""
    name = spec.name
    if spec.type == "double":
        if not _is_number(value) or not math.isfinite(float(value)):
            raise ConfigError(name, "a finite number (double)", value)
        value = float(value)
    elif spec.type == "integer":
        if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)):
            raise ConfigError(name, "an integer", value)
        value = int(value)
    elif spec.type == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(name, "a bool", value)
        value = bool(value)
    elif spec.type == "string":
        if not isinstance(value, str):
            raise ConfigError(name, "a string", value)
    elif spec.type in ("double_array", "string_array"):
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            raise ConfigError(name, f"a list ({spec.type})", value)
        items = list(value)
        if spec.length is not None and len(items) != spec.length:
            raise ConfigError(name, f"a list of {spec.length} elements",
                              f"{len(items)} elements: {items}")
        if spec.type == "double_array":
            for k, item in enumerate(items):
                if not _is_number(item) or not math.isfinite(float(item)):
                    raise ConfigError(f"{name}[{k}]", "a finite number", item)
            value = tuple(float(item) for item in items)
        else:
            for k, item in enumerate(items):
                if not isinstance(item, str):
                    raise ConfigError(f"{name}[{k}]", "a string", item)
            value = tuple(items)
    numbers = value if spec.type == "double_array" else (
        (value,) if spec.type in ("double", "integer") else ())
    for k, number in enumerate(numbers):
        label = f"{name}[{k}]" if spec.type == "double_array" else name
        if spec.min is not None and number < spec.min:
            raise ConfigError(label, f"a value >= {spec.min} {spec.unit}".rstrip(), number)
        if spec.max is not None and number > spec.max:
            raise ConfigError(label, f"a value <= {spec.max} {spec.unit}".rstrip(), number)
    return value


def _check_unit_vectors(values: Mapping[str, object], group: str) -> None:
    comps = np.array([values[f"{group}direction_{axis}"] for axis in "xyz"])
    norms = np.linalg.norm(comps, axis=0)
    for k, norm in enumerate(norms):
        if abs(norm - 1.0) > 1e-6:
            raise ConfigError(f"{group}direction_x/_y/_z[{k}]", "a unit vector (norm 1 +- 1e-6)",
                              f"norm {norm:.9g}")


def _check_consistency(values: Mapping[str, object]) -> None:
    """Relations between parameters that single ranges cannot express."""
    from .geometry import row_matrix  # local import: geometry depends on nothing here
    for group in ("table.sensors.", "table.actuators."):
        _check_unit_vectors(values, group)
        names = values[group + "names"]
        if len(set(names)) != len(names):
            raise ConfigError(group + "names", "unique names", list(names))
        pos = np.array([values[f"{group}position_{axis}_m"] for axis in "xyz"]).T
        dirs = np.array([values[f"{group}direction_{axis}"] for axis in "xyz"]).T
        rank = np.linalg.matrix_rank(row_matrix(pos, dirs), tol=1e-9)
        if rank != 5:
            raise ConfigError(group + "position_*_m / direction_*",
                              "a geometry that observes / actuates all 5 DOF (rank 5)",
                              f"rank {rank}")
    p = "table.actuators."
    d_op = np.array(values[p + "operating_point_m"])
    lower = np.array(values[p + "safety_lower_m"])
    upper = np.array(values[p + "safety_upper_m"])
    k1 = np.array(values[p + "force_law_k1_m"])
    k2 = np.array(values[p + "force_law_k2_m"])
    for j in range(len(d_op)):
        if not lower[j] < d_op[j]:
            raise ConfigError(f"{p}safety_lower_m[{j}]",
                              f"a value below operating_point_m[{j}] = {d_op[j]} m", lower[j])
        if not upper[j] > d_op[j]:
            raise ConfigError(f"{p}safety_upper_m[{j}]",
                              f"a value above operating_point_m[{j}] = {d_op[j]} m", upper[j])
        if not k1[j] - upper[j] > 0.0:
            raise ConfigError(f"{p}force_law_k1_m[{j}]",
                              f"a value above safety_upper_m[{j}] = {upper[j]} m (upper gap "
                              "k1 - d must stay open)", k1[j])
        if not k2[j] + lower[j] > 0.0:
            raise ConfigError(f"{p}force_law_k2_m[{j}]",
                              f"k2 + safety_lower_m[{j}] > 0 (lower gap must stay open)", k2[j])
    from .mass import mass_matrix
    m = values["table.rotor.mass_kg"]
    inertia = (values["table.rotor.inertia_x_kgm2"], values["table.rotor.inertia_y_kgm2"],
               values["table.rotor.inertia_xy_kgm2"])
    eig = np.linalg.eigvalsh(mass_matrix(m, values["table.rotor.cog_m"], inertia))
    if eig.min() <= 0.0:
        raise ConfigError("table.rotor.inertia_*_kgm2 / cog_m",
                          "a positive definite mass matrix (32)", f"eigenvalues {eig}")


@dataclass(frozen=True)
class TableConfig:
    """Validated table parameters, keyed by full name (``"table.rotor.mass_kg"``).

    Build with :meth:`from_parameters`; values are floats, ints, strings and tuples.
    ``config["rotor.mass_kg"]`` and ``config["table.rotor.mass_kg"]`` are the same.
    """

    values: Mapping[str, object] = field(repr=False)

    @classmethod
    def from_parameters(cls, params: Mapping[str, object]) -> TableConfig:
        """Validate a flat parameter mapping; keys outside ``table.`` are ignored.

        Raises
        ------
        ConfigError
            Naming the parameter, what was expected and what came: unknown ``table.*`` names,
            missing required ones (those without default), wrong types, lengths, ranges, and
            inconsistent geometry / gaps / mass matrix.
        """
        known = TABLE_PARAMETERS_BY_NAME
        for name in params:
            if name.startswith(TABLE_PREFIX) and name not in known:
                raise ConfigError(name, "a parameter of amb_model.schema.TABLE_PARAMETERS",
                                  "an unknown name")
        values: dict[str, object] = {}
        for spec in TABLE_PARAMETERS:
            if spec.name in params:
                raw = params[spec.name]
            elif spec.default is not None:
                raw = spec.default
            else:
                raise ConfigError(spec.name, f"a value ({spec.type}, {spec.unit or 'no unit'})",
                                  "nothing (missing)")
            values[spec.name] = _convert(spec, raw)
        _check_consistency(values)
        return cls(MappingProxyType(values))

    def __reduce__(self):
        """Pickled as its values (a read-only mapping does not pickle): for a worker process."""
        return _config_of, (dict(self.values),)

    def __getitem__(self, name: str) -> object:
        if not name.startswith(TABLE_PREFIX):
            name = TABLE_PREFIX + name
        return self.values[name]

    def array(self, name: str) -> np.ndarray:
        """A numeric parameter as a float array (read-only copy)."""
        out = np.array(self[name], dtype=float)
        out.flags.writeable = False
        return out

    def to_parameters(self) -> dict[str, object]:
        """Plain ``{name: value}`` (arrays as lists), e.g. to write a parameter file."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.values.items()}

    def replace(self, changes: Mapping[str, object]) -> TableConfig:
        """A new, re-validated config with some values changed (names with or without
        ``table.``)."""
        params = self.to_parameters()
        for name, value in changes.items():
            params[name if name.startswith(TABLE_PREFIX) else TABLE_PREFIX + name] = value
        return TableConfig.from_parameters(params)


def _config_of(values: dict) -> TableConfig:
    """A TableConfig from the values of one already validated (`TableConfig.__reduce__`)."""
    return TableConfig(MappingProxyType(values))
