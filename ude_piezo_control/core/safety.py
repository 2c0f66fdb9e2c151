"""Safety parameters of the nodes: valid input ranges, timeouts and safe outputs (SI units).

What the nodes do with them (the table of bad inputs and faults is in the README):

- a measurement that is not finite or outside [measurement_min_m, measurement_max_m] is never
  fed to the controller: the previous command is held (the safe voltage before any valid one),
  the event is counted and logged at a throttled rate, and control resumes with the next valid
  sample;
- a reference outside [reference_min_m, reference_max_m] (the stage's travel) is clipped to it
  with a warning; a non-finite one is replaced by the last valid reference;
- no measurement for measurement_timeout_s (wall clock): the controller publishes its safe
  voltage and reports the fault (in lockstep it only reports: simulated time does not advance
  without the plant, and a command would be taken for the next sample);
- no command for command_timeout_s (wall clock): the plant, standing in for the amplifier,
  ramps its input to safe_voltage_v at safe_ramp_v_per_s.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import ParameterError
from .params import ParameterSet, param


@dataclass(frozen=True)
class ControllerSafety(ParameterSet):
    """Input validation and watchdog of the controller node."""

    measurement_min_m: float = param(-10.0e-6, 'Lowest physically valid measurement, m')
    measurement_max_m: float = param(50.0e-6, 'Highest physically valid measurement, m')
    reference_min_m: float = param(
        0.0, 'Lower end of the stage travel; references are clipped to it, m'
    )
    reference_max_m: float = param(
        38.0e-6, 'Upper end of the stage travel (P-753: 38 um); references are clipped to it, m'
    )
    safe_voltage_v: float = param(0.0, 'Command published when the plant falls silent, V')
    measurement_timeout_s: float = param(
        0.5,
        'Wall time without a measurement before the plant counts as silent, s',
        minimum=0.0,
        exclusive_minimum=True,
    )

    def __post_init__(self) -> None:
        self._validate_specs()
        for lo, hi in (
            ('measurement_min_m', 'measurement_max_m'),
            ('reference_min_m', 'reference_max_m'),
        ):
            if getattr(self, lo) >= getattr(self, hi):
                raise ParameterError(
                    lo, getattr(self, lo), f'must be < {hi} = {getattr(self, hi)}'
                )


@dataclass(frozen=True)
class PlantSafety(ParameterSet):
    """The amplifier's own watchdog in the plant node (wall-clock mode)."""

    safe_voltage_v: float = param(0.0, 'Amplifier input the plant ramps to when commands stop, V')
    command_timeout_s: float = param(
        0.2,
        'Wall time without a command before ramping to the safe voltage, s',
        minimum=0.0,
        exclusive_minimum=True,
    )
    safe_ramp_v_per_s: float = param(
        100.0, 'Ramp rate towards the safe voltage, V/s', minimum=0.0, exclusive_minimum=True
    )

    def __post_init__(self) -> None:
        self._validate_specs()
