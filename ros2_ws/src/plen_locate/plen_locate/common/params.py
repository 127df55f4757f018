"""Declaring a node's parameters once, from a table of specs, with ranges and choices.

rclpy itself refuses values outside a descriptor's range and values of the wrong type; the
callback made here adds choices and the node's own checks, and `unknown_overrides` names
parameters given on the command line or in a YAML file that the node does not have (rclpy
would otherwise ignore them silently).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default (its type is the parameter's type), description, bounds.

    ``minimum``/``maximum`` bound integers and floats (inclusive); ``choices`` lists the allowed
    string values; ``read_only`` parameters are fixed after start-up.
    """

    name: str
    default: Any
    description: str
    minimum: float | int | None = None
    maximum: float | int | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False

    def descriptor(self) -> ParameterDescriptor:
        text = self.description + (f" One of: {', '.join(self.choices)}." if self.choices else "")
        descriptor = ParameterDescriptor(name=self.name, description=text, read_only=self.read_only)
        if self.minimum is not None or self.maximum is not None:
            if isinstance(self.default, bool):
                raise TypeError(f"{self.name}: a bool parameter has no range")
            if isinstance(self.default, int):
                descriptor.integer_range = [IntegerRange(
                    from_value=int(self.minimum if self.minimum is not None else -2**63),
                    to_value=int(self.maximum if self.maximum is not None else 2**63 - 1), step=0)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(
                    from_value=float(self.minimum if self.minimum is not None else -1e308),
                    to_value=float(self.maximum if self.maximum is not None else 1e308), step=0.0)]
        return descriptor

    def check(self, value: Any) -> str | None:
        """The reason ``value`` is refused, or None."""
        if self.choices and value not in self.choices:
            return f"{self.name}: '{value}' is not one of {list(self.choices)}"
        return None


def declare_parameters(node: Node, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """Declare every spec on ``node`` and return the values in effect (overrides applied).

    Overrides naming a parameter the node does not have are logged as one error each (they are
    most likely misspelt). Raises `ValueError` for an override outside its choices (ranges and
    types rclpy checks).
    """
    for name in unknown_overrides(node, specs):
        node.get_logger().error(f"unknown parameter '{name}' ignored (known: {', '.join(s.name for s in specs)})")
    values = {}
    for spec in specs:
        value = node.declare_parameter(spec.name, spec.default, spec.descriptor()).value
        reason = spec.check(value)
        if reason:
            raise ValueError(reason)
        values[spec.name] = value
    return values


def unknown_overrides(node: Node, specs: Sequence[ParamSpec]) -> list[str]:
    """Names of parameter overrides given to ``node`` that no spec declares.

    rclpy keeps the overrides in a private attribute and offers no public accessor; the names
    are only read, to tell the user about a misspelt parameter instead of ignoring it.
    """
    declared = {spec.name for spec in specs} | {"use_sim_time", "start_type_description_service"}
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    return sorted(name for name in overrides if name not in declared)


def validator(specs: Sequence[ParamSpec], apply: Callable[[dict[str, Any]], str | None] | None = None
              ) -> Callable[[list[Parameter]], SetParametersResult]:
    """A callback for ``add_on_set_parameters_callback``: choices first, then ``apply``.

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
            reason = spec.check(parameter.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            changed[parameter.name] = parameter.value
        reason = apply(changed) if apply and changed else None
        return SetParametersResult(successful=reason is None, reason=reason or "")

    return on_set


def yaml_defaults(node_name: str, specs: Sequence[ParamSpec]) -> str:
    """The `config/<node>.yaml` text of the defaults (``node: ros__parameters:``)."""
    import yaml

    return yaml.safe_dump({node_name: {"ros__parameters": {s.name: s.default for s in specs}}}, sort_keys=False)


def markdown_table(specs: Sequence[ParamSpec]) -> str:
    """The README's parameter table of a node: name, default, range or choices, description."""
    rows = ["| parameter | default | range | description |", "| --- | --- | --- | --- |"]
    for spec in specs:
        if spec.choices:
            bounds = " / ".join(spec.choices)
        elif spec.minimum is not None or spec.maximum is not None:
            bounds = f"{'' if spec.minimum is None else spec.minimum} .. {'' if spec.maximum is None else spec.maximum}"
        else:
            bounds = ""
        default = "''" if spec.default == "" else spec.default
        text = spec.description.replace("|", "\\|") + (" (read-only)" if spec.read_only else "")
        rows.append(f"| `{spec.name}` | `{default}` | {bounds} | {text} |")
    return "\n".join(rows)
