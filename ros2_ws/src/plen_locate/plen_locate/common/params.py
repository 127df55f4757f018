"""A node's ROS parameters from the settings it declares once (`plen_locate.settings.Setting`).

The descriptors carry the ranges, so ``ros2 param describe`` shows them and rclpy refuses values
out of range or of the wrong ROS type; the callback made here applies the rest of
`Setting.parse` (choices, NaN and infinities, exclusive bounds) and the node's own checks.
`unknown_overrides` names parameters given on the command line or in a YAML file that the node
does not have (rclpy would otherwise ignore them silently), with the likely intended one.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from plen_locate.settings import Setting, closest_name

#: the declaration of one parameter (a node's own parameters are settings too)
ParamSpec = Setting


def descriptor(spec: Setting) -> ParameterDescriptor:
    """The ROS descriptor of a setting: description (with unit and choices), range, read-only."""
    text = spec.description + (f" Unit: {spec.unit}." if spec.unit else "") + \
        (f" One of: {', '.join(str(c) for c in spec.choices)}." if spec.choices else "")
    out = ParameterDescriptor(name=spec.name, description=text, read_only=spec.read_only)
    if spec.minimum is not None or spec.maximum is not None:
        if isinstance(spec.default, int):
            out.integer_range = [IntegerRange(
                from_value=int(spec.minimum if spec.minimum is not None else -2**63),
                to_value=int(spec.maximum if spec.maximum is not None else 2**63 - 1), step=0)]
        else:
            out.floating_point_range = [FloatingPointRange(
                from_value=float(spec.minimum if spec.minimum is not None else -1e308),
                to_value=float(spec.maximum if spec.maximum is not None else 1e308), step=0.0)]
    return out


def declare_parameters(node: Node, specs: Sequence[Setting]) -> dict[str, Any]:
    """Declare every spec on ``node`` and return the values in effect (overrides applied, parsed).

    Overrides naming a parameter the node does not have are logged as one error each (they are
    most likely misspelt), with the likely intended name. An integer override of a float
    parameter is taken as that float (as in YAML settings files). Raises `ValueError` with one
    line for a refused override.
    """
    for name, guess in misspelt_parameters(node, specs).items():
        node.get_logger().error(f"unknown parameter '{name}' ignored" + (f" (did you mean {guess}?)" if guess else "")
                                + f"; known: {', '.join(s.name for s in specs)}")
    overrides = getattr(node, "_parameter_overrides", None)
    values = {}
    for spec in specs:
        override = overrides.get(spec.name) if isinstance(overrides, dict) else None
        if override is not None and isinstance(spec.default, float) and override.type_ == Parameter.Type.INTEGER:
            overrides[spec.name] = Parameter(spec.name, Parameter.Type.DOUBLE, float(override.value))
        try:
            value = node.declare_parameter(spec.name, spec.plain_default, descriptor(spec)).value
        except (InvalidParameterTypeException, InvalidParameterValueException) as error:
            reason = spec.refusal(override.value) if override is not None else None
            raise ValueError(f"parameter {reason and spec.name + ': ' + reason or error}") from None
        try:
            values[spec.name] = spec.parse(value)
        except ValueError as error:
            raise ValueError(f"parameter {error}") from None
    return values


def unknown_overrides(node: Node, specs: Sequence[Setting]) -> list[str]:
    """Names of parameter overrides given to ``node`` that no spec declares.

    rclpy keeps the overrides in a private attribute and offers no public accessor; the names
    are only read, to tell the user about a misspelt parameter instead of ignoring it.
    """
    declared = {spec.name for spec in specs} | {"use_sim_time", "start_type_description_service"}
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    return sorted(name for name in overrides if name not in declared)


def misspelt_parameters(node: Node, specs: Sequence[Setting]) -> dict[str, str | None]:
    """Each unknown override of ``node`` (`unknown_overrides`) with the declared name it most likely misspells."""
    return {name: closest_name(name, [s.name for s in specs]) for name in unknown_overrides(node, specs)}


def with_guesses(message: str, misspelt: dict[str, str | None]) -> str:
    """``message`` ending in "did you mean X?" for each misspelt override whose likely name X it mentions."""
    hints = [f"'{name}' was given: did you mean {guess}?" for name, guess in misspelt.items()
             if guess and guess in message]
    return message + (f" ({'; '.join(hints)})" if hints else "")


def validator(specs: Sequence[Setting], apply: Callable[[dict[str, Any]], str | None] | None = None
              ) -> Callable[[list[Parameter]], SetParametersResult]:
    """A callback for ``add_on_set_parameters_callback``: `Setting.parse` first, then ``apply``.

    ``apply`` receives the changed values by name and returns a reason to refuse, or None after
    taking them into use.
    """
    by_name = {spec.name: spec for spec in specs}

    def on_set(parameters: list[Parameter]) -> SetParametersResult:
        changed = {}
        for parameter in parameters:
            spec = by_name.get(parameter.name)
            if spec is None:
                continue
            reason = spec.refusal(parameter.value)
            if reason:
                return SetParametersResult(successful=False, reason=f"{parameter.name}: {reason}")
            changed[parameter.name] = spec.parse(parameter.value)
        reason = apply(changed) if apply and changed else None
        return SetParametersResult(successful=reason is None, reason=reason or "")

    return on_set

