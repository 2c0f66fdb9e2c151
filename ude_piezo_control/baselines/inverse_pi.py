"""The inverse-PI + PI baseline's feedforward: the controller type of
:mod:`ude_piezo_control.core.inverse_pi` (which the controller node hosts), and the whole-run
feedforward of a baseline design.

f_k = H^-1[r](k + d) / G: the inverse of the stage's rate-independent hysteresis model
applied to the reference d samples ahead (d = the DAC delay), divided by the amplifier gain G.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from ..core.inverse_pi import (
    InversePIFeedforward,
    InversePIModel,
    InversePIPIParameters,
    InversePrandtlIshlinskii,
)

FloatArray = NDArray[np.float64]
Engine = Literal['compiled', 'python']


def inverse_pi_feedforward(
    model: InversePIModel,
    amplifier_gain: float,
    r_ahead: FloatArray,
    engine: Engine = 'compiled',
) -> FloatArray:
    """f_k = H^-1[r](k + d) / G for every sample from rest, from ``r_ahead`` = r(t_k + d T_s)."""
    ff = InversePIFeedforward(model, amplifier_gain, 0)
    if engine == 'python':
        return np.array([ff.step(float(x)) for x in r_ahead], dtype=np.float64)
    return ff.run(np.ascontiguousarray(r_ahead, float))


__all__ = [
    'InversePIFeedforward',
    'InversePIModel',
    'InversePIPIParameters',
    'InversePrandtlIshlinskii',
    'inverse_pi_feedforward',
]
