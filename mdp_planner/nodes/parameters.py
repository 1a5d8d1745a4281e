"""Declared, described, range-checked ROS parameters that are applied all-or-nothing.

Every node lists its parameters as :class:`Param` specs; :class:`ParameterSet` declares
them with a ``ParameterDescriptor`` (description, range), rejects a bad set request with
a reason (nothing half-applied) and tells the node which names changed. A bad value in a
parameter file or override is an error that stops the node (:class:`ParameterError`),
never a silent fall back to the default.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.parameter import Parameter


class ParameterError(ValueError):
    """A parameter file or override holds a value the node cannot start with."""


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
        if isinstance(self.default, (float, list, tuple)):
            # Accept 1 as well as 1.0 (and [2, 2, 0] for a list of floats) from a YAML file
            # or `ros2 param set`; the value is coerced to float.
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

    def allowed(self) -> str:
        """What values this parameter takes, in words (for error messages)."""
        if isinstance(self.default, bool):
            return 'true or false'
        if isinstance(self.default, (int, float)):
            kind = 'a number' if isinstance(self.default, float) else 'an integer'
            if self.low is None and self.high is None:
                return kind
            low = '-inf' if self.low is None else self.low
            high = 'inf' if self.high is None else self.high
            return f'{kind} in [{low}, {high}]'
        if isinstance(self.default, str):
            return f'one of {list(self.choices)}' if self.choices else 'a string'
        if isinstance(self.default, (list, tuple)):
            return 'a list of numbers' if self.default and all(
                isinstance(v, float) for v in self.default) else 'a list'
        return type(self.default).__name__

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
            # The parameter service delivers arrays as array('d', ...), a file as a list.
            if isinstance(value, (str, bytes)) or not isinstance(
                    value, (SequenceABC, array.array)):
                return None, f'{self.name} must be a list, got {value!r}'
            value = list(value)
            if self.default and all(isinstance(v, float) for v in self.default):
                if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
                    return None, f'{self.name} must be a list of numbers, got {value!r}'
                value = [float(v) for v in value]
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
        overrides = getattr(node, '_parameter_overrides', {})
        errors = []
        for spec in specs:
            try:
                # The on-set callback validates (and coerces into self.values) as it declares.
                node.declare_parameter(spec.name, spec.default, spec.descriptor())
            except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
                errors.append(self._describe_rejection(spec, overrides.get(spec.name), exc))
        if errors:
            self._fail(errors)
        self._on_change = on_change

    def _fail(self, errors):
        for error in errors:
            self._node.get_logger().error(error)
        raise ParameterError('; '.join(errors))

    @staticmethod
    def _describe_rejection(spec: Param, override, exc) -> str:
        """One line naming the parameter, the rejected value and what it must be."""
        value = override.value if override is not None else None
        reason = spec.coerce(value)[1] if override is not None else None
        return (f'invalid parameter {spec.name}={value!r}: {reason or exc} '
                f'(allowed: {spec.allowed()}); the node cannot start')

    def validate(self, names: Sequence[str]):
        """Check the values of ``names`` again, now; ParameterError (logged) for a bad one.

        For checks a node defers while unconfigured (map_node reads its files at configure).
        """
        errors = []
        for name in names:
            spec, value = self._specs[name], self.values[name]
            error = spec.coerce(value)[1]
            if error:
                errors.append(self._describe_rejection(spec, Parameter(name, value=value),
                                                       error))
        if errors:
            self._fail(errors)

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
