"""One declarative source for every component's parameters.

Each component (plant, controller, reference) has a frozen dataclass whose fields carry a
:class:`Spec` in their metadata: a description with units, bounds and whether the value may be
changed while running. Construction validates every field against its spec, so an invalid
object cannot exist; the ROS nodes build their parameter descriptors from the same specs and the
YAML loader checks keys and types against them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Iterator, Mapping, TypeVar

from .errors import ParameterError

T = TypeVar('T')

#: Python types a parameter may have (scalars or tuples of scalars, as ROS parameters).
SCALAR_TYPES = (bool, int, float, str)


@dataclass(frozen=True)
class Spec:
    """Description, bounds and mutability of one parameter.

    Parameters
    ----------
    description
        What the parameter is, with its unit.
    minimum, maximum
        Inclusive bounds (``None``: unbounded); for tuples each element is checked.
    exclusive_minimum, exclusive_maximum
        Make the corresponding bound strict.
    read_only
        The value is fixed for the life of a node (e.g. the sample period).
    choices
        For strings, the allowed values.
    """

    description: str
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    exclusive_maximum: bool = False
    read_only: bool = False
    choices: tuple[str, ...] = ()

    def bound_text(self) -> str:
        """Human-readable form of the bounds, e.g. ``'must be > 0'``."""
        parts = []
        if self.minimum is not None:
            parts.append(('> ' if self.exclusive_minimum else '>= ') + repr(self.minimum))
        if self.maximum is not None:
            parts.append(('< ' if self.exclusive_maximum else '<= ') + repr(self.maximum))
        if self.choices:
            return 'must be one of ' + ', '.join(repr(c) for c in self.choices)
        return 'must be ' + ' and '.join(parts) if parts else 'no bound'

    def check(self, name: str, value: Any) -> None:
        """Raise :class:`ParameterError` if ``value`` violates this spec."""
        if isinstance(value, tuple):
            for i, item in enumerate(value):
                self.check(f'{name}[{i}]', item)
            return
        if isinstance(value, str):
            if self.choices and value not in self.choices:
                raise ParameterError(name, value, self.bound_text())
            return
        if isinstance(value, bool):
            return
        # Python ints are compared exactly: float() of one beyond 1e308 would overflow.
        x = value if isinstance(value, int) else float(value)
        if not isinstance(x, int) and not math.isfinite(x):
            raise ParameterError(name, value, 'must be finite')
        low_bad = self.minimum is not None and (
            x <= self.minimum if self.exclusive_minimum else x < self.minimum
        )
        high_bad = self.maximum is not None and (
            x >= self.maximum if self.exclusive_maximum else x > self.maximum
        )
        if low_bad or high_bad:
            raise ParameterError(name, value, self.bound_text())


def param(default: Any, description: str, *, section: str = '', **kwargs: Any) -> Any:
    """Declare a dataclass field with a :class:`Spec` in its metadata.

    ``section``: the field belongs to a named group of parameters (e.g. ``design_model``):
    outside Python (ROS, YAML, ``--set``, bags) it is called ``section.field``.
    """
    metadata = {'spec': Spec(description, **kwargs), 'section': section}
    return dataclasses.field(default=default, metadata=metadata)


def parameter_name(f: dataclasses.Field[Any]) -> str:
    """The name of a field outside Python: ``section.field``, or the field's own name."""
    section = f.metadata.get('section', '')
    return f'{section}.{f.name}' if section else f.name


def parameter_names(cls: type) -> dict[str, str]:
    """{name outside Python: field name} of a parameter dataclass, in field order."""
    return {parameter_name(f): f.name for f, _ in specs(cls)}


def flatten_sections(values: Mapping[str, Any]) -> dict[str, Any]:
    """Turn nested mappings ``{'design_model': {'x': 1}}`` into ``{'design_model.x': 1}`` (a
    ROS parameter file may write a section either way)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            for sub, v in flatten_sections(value).items():
                out[f'{key}.{sub}'] = v
        else:
            out[key] = value
    return out


def specs(cls: type) -> Iterator[tuple[dataclasses.Field[Any], Spec]]:
    """Yield the fields of a parameter dataclass with their specs."""
    for f in dataclasses.fields(cls):
        spec = f.metadata.get('spec')
        if spec is not None:
            yield f, spec


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Convert ``value`` to the type of ``default`` or raise a ParameterError."""
    if isinstance(default, tuple):
        if isinstance(value, (str, bytes)) or not hasattr(value, '__iter__'):
            raise ParameterError(name, value, 'must be a list')
        element = type(default[0]) if default else float
        return tuple(_coerce(f'{name}[{i}]', v, element()) for i, v in enumerate(value))
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise ParameterError(name, value, 'must be true or false')
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ParameterError(name, value, 'must be an integer')
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(name, value, 'must be a number')
        try:
            return float(value)
        except OverflowError:
            raise ParameterError(name, value, 'must be finite') from None
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ParameterError(name, value, 'must be a string')
        return value
    raise TypeError(f'unsupported parameter type for {name}: {type(default).__name__}')


class ParameterSet:
    """Mixin for frozen parameter dataclasses: validation, conversion and updates."""

    #: Names this set was known by in earlier versions: {old name: name}. Accepted by
    #: :meth:`from_mapping` (bags recorded by an earlier version); the configuration loader
    #: refuses them with the new name.
    RENAMED: ClassVar[Mapping[str, str]] = {}
    #: Fields added in later versions: {name: the value that reproduces the earlier
    #: behaviour}, for a recorded run whose parameters lack them (a bag's run info).
    ADDED: ClassVar[Mapping[str, Any]] = {}

    def _validate_specs(self) -> None:
        for f, spec in specs(type(self)):
            name = parameter_name(f)
            value = _coerce(name, getattr(self, f.name), f.default)
            object.__setattr__(self, f.name, value)
            spec.check(name, value)

    def as_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict by their names outside Python (tuples become
        lists)."""
        out: dict[str, Any] = {}
        for f, _ in specs(type(self)):
            value = getattr(self, f.name)
            out[parameter_name(f)] = list(value) if isinstance(value, tuple) else value
        return out

    def replace(self: T, **changes: Any) -> T:
        """Return a validated copy with some fields changed (unknown names are refused)."""
        names = {f.name for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        for key in changes:
            if key not in names:
                raise ParameterError(key, changes[key], 'unknown parameter')
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    @classmethod
    def from_mapping(cls: type[T], values: Mapping[str, Any]) -> T:
        """Build from a mapping of parameter names (outside Python, sections nested or
        dotted, or an earlier version's names) to values; unknown names are refused."""
        names = parameter_names(cls)
        renamed: Mapping[str, str] = getattr(cls, 'RENAMED', {})
        fields: dict[str, Any] = {}
        for key, value in flatten_sections(values).items():
            name = renamed.get(key, key)
            if name not in names:
                raise ParameterError(
                    key,
                    value,
                    f'unknown parameter of {cls.__name__}; known: ' + ', '.join(sorted(names)),
                )
            fields[names[name]] = value
        return cls(**fields)
