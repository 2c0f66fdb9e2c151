"""The controller types: which parameter set builds which stepper of the contract.

A *type* is a structure of controller (``ude``: eq. 9/10 with its internal model; ``pid``:
parallel PID/PI with anti-windup); a *design* is one parameter set of a type (the paper's UDE
gains, a tuned UDE file, a Ziegler-Nichols PID). The controller node's read-only
``controller_type`` and the CLI's ``--controller`` take a type; the parameters are those of the
type's parameter set. A new controller type is a parameter set with ``realisation()`` (see
:mod:`~ude_piezo_control.core.controller`) and one row here.
"""

from __future__ import annotations

from typing import Any

from .controller import LinearController
from .errors import ParameterError
from .inverse_pi import InversePIPIParameters
from .params import ParameterSet
from .pid import PIDController, PIDParameters
from .ude import ControllerParameters, UDEController

#: type name -> its parameter set.
CONTROLLER_TYPES: dict[str, type[ParameterSet]] = {
    'ude': ControllerParameters,
    'pid': PIDParameters,
    'inverse-pi+pi': InversePIPIParameters,
}
#: One line per type, for --help.
SUMMARIES = {
    'ude': 'the output-feedback UDE of eq. (9)/(10) (default: the paper gains, Section IV.B)',
    'pid': 'parallel PID/PI, derivative filter, back-calculation anti-windup (error feedback)',
    'inverse-pi+pi': 'inverse Prandtl-Ishlinskii feedforward of the reference d samples ahead '
    '+ PID/PI feedback',
}


def parameters_class(name: str) -> type[ParameterSet]:
    """The parameter set of controller type ``name`` (ParameterError if unknown)."""
    try:
        return CONTROLLER_TYPES[name]
    except KeyError:
        raise ParameterError(
            'controller_type', name, 'must be one of ' + ', '.join(CONTROLLER_TYPES)
        ) from None


def type_of(params: ParameterSet) -> str:
    """The type name of a controller parameter set."""
    for name, cls in CONTROLLER_TYPES.items():
        if type(params) is cls:
            return name
    raise ParameterError('controller', type(params).__name__, 'is not a controller type')


def make_stepper(params: Any) -> LinearController:
    """The plain-Python stepper of ``params`` (validated: its realisation is built).

    The feedback part only: a type with a feedforward (``inverse-pi+pi``) also gives its
    :func:`feedforward_source`, whose f_k the caller passes to ``update``.
    """
    if isinstance(params, ControllerParameters):
        return UDEController(params.discretise())
    if isinstance(params, PIDParameters):
        return PIDController(params)
    raise ParameterError('controller', type(params).__name__, 'is not a controller type')


def feedforward_source(params: Any) -> Any:
    """The feedforward stepper of a type that has one (its ``lookahead_samples``, ``step``,
    ``run``, ``reset``), else None."""
    make = getattr(params, 'feedforward_source', None)
    return None if make is None else make()


def retune(stepper: LinearController, params: Any) -> None:
    """Apply a new parameter set of the same type between samples (states kept)."""
    if isinstance(stepper, UDEController) and isinstance(params, ControllerParameters):
        stepper.retune(params.discretise())
    elif isinstance(stepper, PIDController) and isinstance(params, PIDParameters):
        stepper.params = params
        stepper.retune(params.realisation())  # I, D and the previous error keep their values
    else:
        raise ParameterError('controller', type(params).__name__, 'cannot change type')
