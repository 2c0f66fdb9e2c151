"""The conventional UDE: first-order G_f, no internal model, T_f chosen by a margin rule.

It needs no loop or controller of its own: it is a
:class:`~ude_piezo_control.core.ude.ControllerParameters` without harmonics, run like every
UDE design.
"""

from __future__ import annotations

import math

from ..core.errors import ParameterError
from ..core.plant import PlantParameters
from ..core.ude import ControllerParameters


def conventional_ude(
    plant: PlantParameters,
    base: ControllerParameters,
    gain_margin_db: float | None = None,
    phase_margin_deg: float | None = None,
) -> tuple[ControllerParameters, dict[str, float]]:
    """The conventional UDE (G_f = 1 / (T_f s + 1)) with T_f chosen by a margin rule.

    Rule: keep a, b, a_m, b_m and k of ``base`` (the paper's), drop the internal model, and
    take the smallest T_f (widest filter, best disturbance rejection) for which the linear
    loop on ``plant`` keeps the tuner's margins (6 dB gain, 30 deg phase, stable) at every
    slope of the large-signal hysteresis range; found by bisection on log alpha over
    alpha = 1 / T_f in [1e2, 1e5] rad/s. On the ``default`` plant with k = 2e5: alpha =
    3153 rad/s, T_f = 317 us (alpha = 5000 already leaves only 2 dB of gain margin).
    """
    from ..design.report import GAIN_MARGIN_DB, PHASE_MARGIN_DEG
    from ..design.tune import _Loops, large_signal_gains

    gm = GAIN_MARGIN_DB if gain_margin_db is None else gain_margin_db
    pm = PHASE_MARGIN_DEG if phase_margin_deg is None else phase_margin_deg
    loops = _Loops([plant], large_signal_gains(plant))

    def make(alpha: float) -> ControllerParameters:
        return base.replace(
            internal_model_harmonics=(),
            internal_model_alpha_rad_s=(),
            internal_model_beta_rad2_s2=(),
            filter_alpha_rad_s=alpha,
        )

    def ok(alpha: float) -> bool:
        r = loops.check(make(alpha).discretise())
        return (
            r['max_abs_pole'] < 1.0
            and r['gain_margin_db'] >= gm
            and r['gain_reduction_margin_db'] <= -gm
            and r['phase_margin_deg'] >= pm
        )

    lo, hi = math.log(1.0e2), math.log(1.0e5)
    if not ok(math.exp(lo)):
        raise ParameterError(
            'filter_alpha_rad_s', 1.0e2, 'no first-order G_f keeps the margins on this plant'
        )
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if ok(math.exp(mid)):
            lo = mid
        else:
            hi = mid
    alpha = math.exp(lo)
    return make(alpha), {'filter_alpha_rad_s': alpha, 'filter_time_constant_s': 1.0 / alpha}


__all__ = ['conventional_ude']
