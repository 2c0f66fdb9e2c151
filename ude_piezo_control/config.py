"""Run configuration: presets, ROS-style YAML files and ``KEY=VALUE`` overrides.

A YAML file has the layout the ROS nodes read (``node_name: ros__parameters: {...}``) with the
node names ``piezo_plant``, ``ude_controller`` and ``reference_generator`` (``/**`` applies to
all three, e.g. for ``sample_period_s`` and the amplifier's input limits
``input_voltage_min_v``/``input_voltage_max_v``, which the plant enforces and the controller's
command limits must lie within; plant and controller must agree on them, or the configuration
is refused, as the controller node refuses to start). Unknown node names and unknown parameter
names are errors, never silently ignored. Overrides name a component and a field:
``plant.damping_ratio=0.1``, ``controller.error_gain_per_s=1.0e5``,
``reference.waveform=triangle`` (the node names work as prefixes too). The controller's design
model (:mod:`~ude_piezo_control.core.design_model`) is a section of its own: a ``design_model:``
mapping under ``ude_controller``'s parameters (or dotted keys ``design_model.<field>``), and
``--set design_model.<field>=VALUE``; so is the UDE's harmonic suppression
(``harmonic_suppression.<field>``, :mod:`~ude_piezo_control.core.suppression`).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from .core.controllers import CONTROLLER_TYPES, parameters_class, type_of
from .core.design_model import SECTION as DESIGN_MODEL
from .core.design_model import DesignModel, DesignModelFields
from .core.errors import ParameterError
from .core.params import ParameterSet, flatten_sections, parameter_names
from .core.plant import PRESETS, PlantParameters, preset
from .core.reference import ReferenceParameters, Sampled, sampled_from_rows
from .core.suppression import SECTION as SUPPRESSION
from .core.ude import ControllerParameters

NODE_NAMES = {
    'piezo_plant': 'plant',
    'ude_controller': 'controller',
    'reference_generator': 'reference',
}
COMPONENTS: dict[str, type[ParameterSet]] = {
    'plant': PlantParameters,
    'controller': ControllerParameters,
    'reference': ReferenceParameters,
}
#: Parameters every node has besides its own (ROS's own, or read by the graph tooling).
COMMON_KEYS = {'use_sim_time'}
#: The controller node's read-only choice of controller type (its parameters follow it).
CONTROLLER_TYPE_KEY = 'controller_type'
#: The amplifier's input limits: the plant's hardware, known to the controller as well.
AMPLIFIER_KEYS = ('input_voltage_min_v', 'input_voltage_max_v')


#: Design-model fields a controller type carries but no part of it uses (the tuner is the
#: UDE's only).
UNUSED_DESIGN_MODEL = {
    'inverse-pi+pi': (
        'first_order_pole_rad_s',
        'first_order_gain_m_per_v_s',
        'resonance_frequency_hz',
        'damping_ratio',
    ),
}


class ConfigError(ValueError):
    """A configuration file or override is malformed; the message names file and key."""


@dataclass(frozen=True)
class RunConfig:
    """Parameters of all three components of one run."""

    plant: PlantParameters
    #: A parameter set of one of the controller types (`~ude_piezo_control.core.controllers`).
    controller: Any
    reference: ReferenceParameters
    preset: str = 'default'
    #: Remarks from building it (e.g. a file's design_model section a type has no use for).
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        periods = {
            'plant': self.plant.sample_period_s,
            'controller': self.controller.sample_period_s,
            'reference': self.reference.sample_period_s,
        }
        if len(set(periods.values())) != 1:
            raise ParameterError(
                'sample_period_s', periods, 'must be the same for plant, controller and reference'
            )
        for name in AMPLIFIER_KEYS:
            values = {
                'plant': getattr(self.plant, name),
                'controller': getattr(self.controller, name),
            }
            if values['plant'] != values['controller']:
                raise ParameterError(
                    name,
                    values,
                    'the amplifier limits must be the same for '
                    'plant and controller (give them once, in the /** '
                    'section of the YAML; with --set, for both)',
                )

    @property
    def sample_period_s(self) -> float:
        """The common sample period."""
        return self.plant.sample_period_s

    @property
    def controller_type(self) -> str:
        """The controller's type (``ude``, ``pid``)."""
        return type_of(self.controller)

    def as_ros_parameters(self) -> dict[str, dict[str, dict[str, Any]]]:
        """The configuration as a ROS parameter file mapping (node -> ros__parameters)."""
        out = {}
        for node, comp in NODE_NAMES.items():
            out[node] = {'ros__parameters': getattr(self, comp).as_dict()}
        out['ude_controller']['ros__parameters'][CONTROLLER_TYPE_KEY] = self.controller_type
        return out

    def warnings(self) -> list[str]:
        """Consistency remarks that are not errors (a deliberate mismatch is allowed)."""
        notes = list(self.notes)
        r, c = self.reference, self.controller
        unused = UNUSED_DESIGN_MODEL.get(self.controller_type, ())
        changed = [n for n in unused if getattr(c, n) != getattr(DesignModel(), n)]
        if changed:
            notes.append(
                f'the {self.controller_type} controller does not use '
                + ', '.join(f'{DESIGN_MODEL}.{n}' for n in changed)
                + ' (set, no effect)'
            )
        if (
            isinstance(c, ControllerParameters)
            and r.waveform == 'sine'
            and c.internal_model_harmonics
            and not math.isclose(r.frequency_hz, c.internal_model_frequency_hz, rel_tol=1e-9)
        ):
            notes.append(
                f'the internal model is at {c.internal_model_frequency_hz} Hz but the '
                f'reference at {r.frequency_hz} Hz (use --frequency to set both)'
            )
        return notes


def parse_value(text: str) -> Any:
    """Parse an override value: numbers (``1e-3`` included), booleans, lists, strings."""
    stripped = text.strip()
    for conv in (int, float):
        try:
            return conv(stripped)
        except ValueError:
            pass
    try:
        value = yaml.safe_load(stripped)
    except yaml.YAMLError:
        return stripped
    if isinstance(value, list):
        return [parse_value(str(v)) if isinstance(v, str) else v for v in value]
    return value


def _suggest(key: str, options: Iterable[str]) -> str:
    close = difflib.get_close_matches(key, list(options), n=1)
    return f' (did you mean {close[0]!r}?)' if close else ''


def _component(name: str) -> str:
    if name in COMPONENTS:
        return name
    if name in NODE_NAMES:
        return NODE_NAMES[name]
    raise ConfigError(
        f'unknown component {name!r}; use one of '
        + ', '.join(list(COMPONENTS) + list(NODE_NAMES))
        + _suggest(name, list(COMPONENTS) + list(NODE_NAMES))
    )


def _classes(component: str, controller_type: str | None = None) -> list[Any]:
    if component != 'controller':
        return [COMPONENTS[component]]
    if controller_type is None:
        return list(CONTROLLER_TYPES.values())
    return [parameters_class(controller_type)]


def _field_names(component: str, controller_type: str | None = None) -> list[str]:
    """The keys of a component; the controller's: of its type, or of any type (None)."""
    names = [CONTROLLER_TYPE_KEY] if component == 'controller' else []
    for c in _classes(component, controller_type):
        names += [n for n in parameter_names(c) if n not in names]
    return names


def _check_key(component: str, key: str, where: str) -> None:
    names = _field_names(component)
    if key not in names:
        renamed = {k: v for c in _classes(component) for k, v in c.RENAMED.items()}
        hint = (
            f' (renamed to {renamed[key]!r}: the design model is a section of its own)'
            if key in renamed
            else _suggest(key, names)
        )
        raise ConfigError(f'{where}: unknown parameter {key!r} of {component}{hint}')


def _numeric_hint(value: Any) -> str:
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return ''
        return ' (YAML reads 1e-3 as a string: write 1.0e-3)'
    return ''


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the
    last one silently: a file with two ``harmonic_suppression:`` sections ran the second)."""

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        seen: dict[Any, Any] = {}
        for key_node, _ in getattr(node, 'value', ()):
            if key_node.tag == 'tag:yaml.org,2002:merge':
                continue  # a merge key (<<: *anchor): its keys may be overridden here
            key = self.construct_object(key_node, deep=deep)
            try:
                again = key in seen
            except TypeError:  # unhashable: the loader itself reports it
                continue
            if again:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f'the key {key!r} is given twice (line {seen[key] + 1} and line '
                    f'{key_node.start_mark.line + 1})',
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read a ROS parameter file into {component: {field: value}}; every key is checked."""
    p = Path(path)
    try:
        doc = yaml.load(p.read_text(), Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader)
    except OSError as exc:
        raise ConfigError(f'{p}: cannot read: {exc.strerror or exc}') from None
    except yaml.YAMLError as exc:
        raise ConfigError(f'{p}: not valid YAML: {str(exc).splitlines()[0]}') from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f'{p}: expected a mapping of node names at the top level')
    out: dict[str, dict[str, Any]] = {c: {} for c in COMPONENTS}
    for node, body in doc.items():
        node_name = str(node).lstrip('/')
        targets: list[str]
        if node_name in ('**', '*'):
            targets = list(COMPONENTS)
        elif node_name in NODE_NAMES:
            targets = [NODE_NAMES[node_name]]
        else:
            raise ConfigError(
                f'{p}: unknown node name {node!r}; known: '
                + ', '.join(NODE_NAMES)
                + _suggest(node_name, NODE_NAMES)
            )
        if not isinstance(body, dict) or set(body) != {'ros__parameters'}:
            raise ConfigError(f'{p}: {node}: expected exactly one key ros__parameters')
        params = body['ros__parameters'] or {}
        if not isinstance(params, dict):
            raise ConfigError(f'{p}: {node}.ros__parameters must be a mapping')
        for key, value in flatten_sections(params).items():
            if key in COMMON_KEYS:
                continue
            if len(targets) == 1:
                _check_key(targets[0], key, f'{p}: {node}')
                owners = targets
            else:
                owners = [c for c in targets if key in _field_names(c)]
                if not owners:
                    raise ConfigError(f'{p}: {node}: unknown parameter {key!r}')
            for comp in owners:
                out[comp][key] = value
    return out


def parse_overrides(items: Iterable[str]) -> dict[str, dict[str, Any]]:
    """Parse ``component.field=value`` strings into {component: {field: value}}."""
    out: dict[str, dict[str, Any]] = {c: {} for c in COMPONENTS}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep:
            raise ConfigError(f'--set {item!r}: expected KEY=VALUE')
        comp, dot, name = key.strip().partition('.')
        if not dot:
            raise ConfigError(
                f'--set {item!r}: the key needs a component, e.g. plant.damping_ratio'
            )
        if comp in (DESIGN_MODEL, SUPPRESSION):  # controller sections: controller.<section>.<f>
            comp, name = 'controller', key.strip()
        comp = _component(comp)
        _check_key(comp, name, f'--set {key}')
        out[comp][name] = parse_value(value)
    return out


def _build_controller(
    values: Mapping[str, Any], controller_type: str | None, source: str
) -> ParameterSet:
    """The controller of the type asked for (else the YAML's ``controller_type``, else ude)."""
    given = values.get(CONTROLLER_TYPE_KEY)
    if controller_type is None:
        controller_type = 'ude' if given is None else str(given)
    elif given is not None and given != controller_type:
        raise ConfigError(
            f'{source}: the configuration has controller_type {given!r} but the run asks '
            f'for {controller_type!r}'
        )
    cls = parameters_class(controller_type)
    body = {k: v for k, v in values.items() if k != CONTROLLER_TYPE_KEY}
    names = _field_names('controller', controller_type)
    for key in body:
        if key not in names:
            raise ConfigError(
                f'{source}: unknown parameter {key!r} of a {controller_type} controller'
                + _suggest(key, names)
            )
    built: ParameterSet = _build(cls, body, source)
    return built


def _build(cls: type[ParameterSet], base: Mapping[str, Any], source: str) -> Any:
    try:
        return cls.from_mapping(base)
    except ParameterError as exc:
        hint = _numeric_hint(exc.value)
        raise ParameterError(exc.field, exc.value, exc.bound + hint + f' [{source}]') from None
    except TypeError as exc:
        raise ConfigError(f'{source}: {exc}') from None


def build_config(
    preset_name: str = 'default',
    files: Iterable[str | Path] = (),
    overrides: Iterable[str] = (),
    frequency_hz: float | None = None,
    controller_type: str | None = None,
    controller_design: Any = None,
) -> RunConfig:
    """Combine, in order of precedence: preset < files < ``frequency_hz`` < overrides.

    ``controller_type`` (``ude``, ``pid``; default: the ``controller_type`` the overrides or
    files give, else ``ude``) picks the controller's parameter set.
    ``controller_design(type, plant)``, if given, returns the design values that type starts
    from on the plant built here (e.g. the Ziegler-Nichols PID), or None for none: they come
    between the preset and the files, so a file or ``--set`` still overrides them.
    """
    if preset_name not in PRESETS:
        raise ParameterError('preset', preset_name, 'must be one of ' + ', '.join(PRESETS))
    values: dict[str, dict[str, Any]] = {c: {} for c in COMPONENTS}
    values['plant'].update(PRESETS[preset_name])
    sources = [f'preset {preset_name}']
    for f in files:
        for comp, vals in load_yaml(f).items():
            values[comp].update(vals)
        sources.append(str(f))
    ov = parse_overrides(overrides)
    ctype = str(
        controller_type
        or ov['controller'].get(CONTROLLER_TYPE_KEY)
        or values['controller'].get(CONTROLLER_TYPE_KEY)
        or 'ude'
    )
    if frequency_hz is not None:
        values['reference']['frequency_hz'] = frequency_hz
        if ctype == 'ude':
            values['controller']['internal_model_frequency_hz'] = frequency_hz
    for comp, vals in ov.items():
        values[comp].update(vals)
    src = ', '.join(sources)
    plant = _build(PlantParameters, values['plant'], src)
    notes: list[str] = []
    if not issubclass(parameters_class(ctype), DesignModelFields):
        # A type without a design model (pid): a file's design_model section (e.g. the one
        # `ude-piezo identify --write-config` writes) is set aside, not an error; --set is.
        dropped = [k for k in values['controller'] if k.startswith(DESIGN_MODEL + '.')]
        dropped = [k for k in dropped if k not in ov['controller']]
        for k in dropped:
            del values['controller'][k]
        if dropped:
            notes.append(
                f"the {ctype} controller has no design model: the files' {DESIGN_MODEL} section "
                f'({len(dropped)} keys) is not used'
            )
    ctrl_values = values['controller']
    design = None if controller_design is None else controller_design(ctype, plant)
    if design is not None:
        kept = {
            k: v for k, v in dict(design).items() if k not in ('sample_period_s',) + AMPLIFIER_KEYS
        }
        ctrl_values = {**kept, **values['controller']}  # files and --set win
    ctrl = _build_controller(ctrl_values, controller_type, src)
    ref = _build(ReferenceParameters, values['reference'], src)
    return RunConfig(plant, ctrl, ref, preset_name, tuple(notes))


def load_samples_csv(path: str) -> Sampled:
    """Read a reference from a CSV file of ``time_s,reference_m`` rows (a header is allowed)."""
    import csv

    rows: list[tuple[float, float]] = []
    try:
        with open(path, newline='') as fh:
            for lineno, row in enumerate(csv.reader(fh), start=1):
                if not row or row[0].lstrip().startswith('#'):
                    continue
                try:
                    rows.append((float(row[0]), float(row[1])))
                except (ValueError, IndexError):
                    if lineno == 1 and not rows:
                        continue  # header
                    raise ConfigError(
                        f'{path}:{lineno}: expected two numbers (time_s, reference_m), got {row!r}'
                    ) from None
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read: {exc.strerror or exc}') from None
    if not rows:
        raise ConfigError(f'{path}: no samples')
    return sampled_from_rows(rows)


__all__ = [
    'ConfigError',
    'RunConfig',
    'build_config',
    'load_yaml',
    'parse_overrides',
    'parse_value',
    'load_samples_csv',
    'preset',
]


def default_bag_dir(root: str = 'runs', prefix: str = 'run') -> str:
    """A fresh ``<root>/<prefix>-<time>`` bag directory (never an existing one)."""
    import datetime
    import os

    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    base = os.path.join(root, f'{prefix}-{stamp}')
    path, i = base, 1
    while os.path.exists(path):
        i += 1
        path = f'{base}-{i}'
    return path
