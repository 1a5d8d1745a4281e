"""Declared, described, range-checked ROS parameters that are applied all-or-nothing.

Every node lists its parameters as :class:`Param` specs; :class:`ParameterSet` declares
them with a ``ParameterDescriptor`` (description, range), rejects a bad set request with
a reason (nothing half-applied) and tells the node which names changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter


@dataclass(frozen=True)
class Param:
    """One parameter: name, default (its type is the parameter's type) and its constraints.

    ``low``/``high`` bound numbers (inclusive), ``choices`` restricts strings, ``check``
    returns an error string for any other invalid value (or None when valid).
    """

    name: str
    default: Any
    description: str
    low: Optional[float] = None
    high: Optional[float] = None
    choices: Optional[Sequence[str]] = None
    check: Optional[Callable[[Any], Optional[str]]] = None
    read_only: bool = False

    def descriptor(self) -> ParameterDescriptor:
        """The ROS descriptor shown by ``ros2 param describe``."""
        text = self.description
        if self.choices:
            text += f" (one of: {', '.join(self.choices)})"
        d = ParameterDescriptor(description=text, read_only=self.read_only)
        if isinstance(self.default, float):
            # Accept 1 as well as 1.0 from a YAML file; the value is coerced to float.
            d.dynamic_typing = True
        if isinstance(self.default, bool):
            return d
        if isinstance(self.default, int) and (self.low is not None or self.high is not None):
            d.integer_range = [IntegerRange(
                from_value=int(self.low if self.low is not None else -2**63),
                to_value=int(self.high if self.high is not None else 2**63 - 1), step=0)]
        elif isinstance(self.default, float) and (self.low is not None
                                                  or self.high is not None):
            d.floating_point_range = [FloatingPointRange(
                from_value=float(self.low if self.low is not None else -math.inf),
                to_value=float(self.high if self.high is not None else math.inf), step=0.0)]
        return d

    def coerce(self, value):
        """Return ``(value, error)``: the value in this parameter's type, or an error string."""
        if isinstance(self.default, bool):
            if not isinstance(value, bool):
                return None, f'{self.name} must be a bool, got {value!r}'
        elif isinstance(self.default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return None, f'{self.name} must be a number, got {value!r}'
            value = float(value)
            if not math.isfinite(value):
                return None, f'{self.name} must be finite, got {value}'
        elif isinstance(self.default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                return None, f'{self.name} must be an integer, got {value!r}'
        elif isinstance(self.default, str):
            if not isinstance(value, str):
                return None, f'{self.name} must be a string, got {value!r}'
        elif isinstance(self.default, (list, tuple)):
            if not isinstance(value, (list, tuple)):
                return None, f'{self.name} must be a list, got {value!r}'
            value = list(value)
        if self.low is not None and value < self.low:
            return None, f'{self.name}={value} is below its minimum {self.low}'
        if self.high is not None and value > self.high:
            return None, f'{self.name}={value} is above its maximum {self.high}'
        if self.choices is not None and value not in self.choices:
            return None, f'{self.name}="{value}" is not one of {list(self.choices)}'
        if self.check is not None:
            error = self.check(value)
            if error:
                return None, f'{self.name}: {error}'
        return value, None


class ParameterSet:
    """Declare ``specs`` on ``node``, keep their validated values in ``self.values``.

    ``on_change(names)`` runs after a successful set with the names whose value changed;
    it must be quick (schedule heavy work elsewhere) and must not set parameters.
    ``cross_check(values)`` may veto a combination (returns an error string or None).
    """

    def __init__(self, node, specs: Sequence[Param],
                 on_change: Optional[Callable[[set], None]] = None,
                 cross_check: Optional[Callable[[dict], Optional[str]]] = None):
        self._node = node
        self._specs = {s.name: s for s in specs}
        self._on_change = None
        self._cross_check = cross_check
        self.values = {s.name: s.default for s in specs}
        node.add_on_set_parameters_callback(self._on_set)
        for spec in specs:
            try:
                param = node.declare_parameter(spec.name, spec.default, spec.descriptor())
            except InvalidParameterValueException as exc:
                # A bad value in the parameter file: say so and run with the default.
                node.get_logger().error(f'{exc}; using the default {spec.default!r}')
                node.undeclare_parameter(spec.name) if node.has_parameter(spec.name) else None
                param = node.declare_parameter(
                    spec.name, spec.default, spec.descriptor(),
                    ignore_override=True)
            value, _ = spec.coerce(param.value)
            self.values[spec.name] = spec.default if value is None else value
        self._on_change = on_change

    def __getitem__(self, name):
        return self.values[name]

    def _on_set(self, params: Sequence[Parameter]) -> SetParametersResult:
        new = dict(self.values)
        for p in params:
            spec = self._specs.get(p.name)
            if spec is None:
                continue  # use_sim_time and friends are the node's own business
            value, error = spec.coerce(p.value)
            if error:
                return SetParametersResult(successful=False, reason=error)
            new[p.name] = value
        if self._cross_check is not None:
            error = self._cross_check(new)
            if error:
                return SetParametersResult(successful=False, reason=error)
        changed = {k for k in new if new[k] != self.values[k]}
        self.values = new
        if changed and self._on_change is not None:
            self._on_change(changed)
        return SetParametersResult(successful=True)
