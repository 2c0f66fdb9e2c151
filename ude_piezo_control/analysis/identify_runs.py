"""Identification from recorded runs: bags with ``/voltage`` and ``/displacement`` -> a model.

``identify_bags`` reads each bag (ours from ``ude-piezo excite``, or any producer's), pairs the
commands with the measurements, and fits what the records support
(`~ude_piezo_control.analysis.identify`):

- pairing: in a lockstep bag of ours (run info with ``mode: lockstep``) message i of each topic is
  sample i (u_k the command of step k, y_k the measurement read before it); in any other bag each
  ``/displacement`` sample takes the newest ``/voltage`` logged at or before it (the command the
  stage holds), the sample period being the median spacing of ``/displacement``;
- the linear part, from the first bag whose excitation is broadband (multisine, random phase,
  chirp, PRBS; for a bag without run info: any bag whose command is not a slow sine): the H1
  frequency response with its coherence, then the ZOH resonance fit with ~95 % intervals, and
  the test whether the data demand a second mode (`second_mode_check`; if they do, the first
  mode's numbers are those of the two-mode fit). The excitation's ramp-in is dropped; a
  multisine is analysed over whole periods with a boxcar window (one more period, the
  transient, dropped), the others with Welch's Hann-windowed segments. In a bag without run
  info a command whose end is periodic (`periodic_part`) is taken as a multisine of that
  period. Its static gain is the
  small-signal gain dy/du around the operating point (the hysteresis acting as a local gain);
- the hysteresis, from bags whose excitation is a slow ``sine``: PI weights by NNLS on every
  such bag but the last, which is held out and predicted (with a single sine bag: fitted, not
  validated). When the fitted sines have two or more frequencies (ratio >= 1.5) the rate
  coefficient beta is fitted too. When a linear part was identified the regressors pass
  through its unit-gain resonance and whole-sample delay (the plant section's linear stage),
  so the loops are not widened by the resonance's lag. Volts are those the bag records (the
  amplifier input: the amplifier gain is inside the weights, so a plant section written from
  it has ``amplifier_gain: 1.0``).

``plant_section`` turns the result into the parameters of a ``piezo_plant`` YAML section,
``design_model_section`` into the controller's design model (issue 12), ``config_document``
into the whole file ``--write-config`` writes.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..bag.errors import BagError
from .identify import (
    fit_pi,
    fit_resonance,
    frequency_response,
    resonance_filter,
    second_mode_check,
    validate_pi,
)

FloatArray = NDArray[np.float64]
BROADBAND = ('multisine', 'random_phase', 'chirp', 'prbs')
#: A resonance fit missing the measured response by more RMS than this (dB) is refused.
MAX_FIT_ERROR_DB = 3.0
#: Fewest samples a record must hold after its ramp-in (and a multisine's transient period).
MIN_SAMPLES = 256


class IdentificationError(ValueError):
    """A bag cannot give what identification needs (too short, too little coherence, ...)."""


def _excitation_info(parameters: dict[str, Any] | None) -> tuple[dict[str, Any] | None, str]:
    nodes = (parameters or {}).get('nodes') or {}
    exc = nodes.get('excitation_source') if isinstance(nodes, dict) else None
    modes = {v.get('mode') for v in nodes.values() if isinstance(v, dict)} if nodes else set()
    return (exc if isinstance(exc, dict) else None), ('lockstep' if modes == {'lockstep'} else '')


def read_record(path: str | Path) -> dict[str, Any]:
    """u (V) and y (m) of one bag, paired as the module notes say, with what the bag says."""
    from ..bag.reader import read_bag

    root = Path(path)
    bag = read_bag(root, topics=['/voltage', '/displacement'])
    missing = [t for t in ('/voltage', '/displacement') if t not in bag.topics]
    if missing:
        raise BagError(root, f'missing topic(s) {", ".join(missing)}: identification needs both')
    u_t, y_t = bag.topics['/voltage'], bag.topics['/displacement']
    if u_t.values is None or y_t.values is None:
        raise BagError(root, '/voltage and /displacement must be std_msgs/msg/Float64')
    exc, mode = _excitation_info(bag.parameters)
    u_all = np.asarray(u_t.values, dtype=np.float64)
    y_all = np.asarray(y_t.values, dtype=np.float64)
    if mode == 'lockstep':
        n = min(u_all.size, y_all.size)
        u, y = u_all[:n], y_all[:n]
        ts = (
            float(exc['sample_period_s'])
            if exc
            else float(np.median(np.diff(y_t.log_time_ns))) / 1e9
        )
        pairing = 'sample'
    else:
        idx = np.searchsorted(u_t.log_time_ns, y_t.log_time_ns, side='right') - 1
        ok = idx >= 0
        u, y = u_all[idx[ok]], y_all[ok]
        if y.size < 2:
            raise BagError(root, 'no /displacement sample comes after a /voltage one')
        ts = float(np.median(np.diff(y_t.log_time_ns[ok]))) / 1e9
        pairing = 'log_time'
    if not (math.isfinite(ts) and ts > 0.0):
        raise BagError(root, f'sample period {ts!r} s from the log times: cannot identify')
    signal = (exc or {}).get('signal') or _guess_signal(u, ts)
    frequency = (
        float(exc['frequency_hz']) if exc and 'frequency_hz' in exc else _main_frequency(u, ts)
    )
    return {
        'path': str(root),
        'u_v': u,
        'y_m': y,
        'sample_period_s': ts,
        'pairing': pairing,
        'excitation': exc,
        'signal': signal,
        'frequency_hz': frequency if signal == 'sine' else None,
        'ramp_in_s': float((exc or {}).get('ramp_in_s', 0.0)),
    }


def _main_frequency(u: FloatArray, ts: float) -> float:
    """The frequency of the largest spectral line of u (its mean removed), Hz."""
    x = u - np.mean(u)
    if x.size < 16 or not np.any(x):
        return 0.0
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    return float(np.fft.rfftfreq(x.size, ts)[int(np.argmax(spec[1:])) + 1])


def _guess_signal(u: FloatArray, ts: float) -> str:
    """A bag without run info: 'sine' when one spectral line at or below 200 Hz holds 80 % of
    the power of the record after its first fifth (where a ramp-in would be)."""
    x = u[u.size // 5 :]
    x = x - np.mean(x)
    if x.size < 16 or not np.any(x):
        return 'unknown'
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    f = np.fft.rfftfreq(x.size, ts)
    k = int(np.argmax(spec[1:])) + 1
    share = float(np.sum(spec[max(k - 1, 1) : k + 2]) / np.sum(spec[1:]))
    return 'sine' if f[k] <= 200.0 and share > 0.8 else 'broadband'


def periodic_part(u: FloatArray) -> tuple[int, int] | None:
    """(first sample, period) of the periodic end of a command, or None if it is not periodic.

    The period P is the shortest lag (16 .. a quarter of the record) at which the last P
    samples repeat the P before them (within 1e-9 of the command's peak-to-peak); the
    periodic part then goes back period by period as long as each equals the last. A bag
    without run info holding a multisine is so analysed like ours: over whole periods.
    """
    n = u.size
    tol = 1e-9 * max(float(np.ptp(u)), 1e-300)
    tail = u[n // 2 :] - np.mean(u[n // 2 :])
    if tail.size < 64 or not np.any(tail):
        return None
    m = tail.size
    ac = np.fft.irfft(np.abs(np.fft.rfft(tail, 2 * m)) ** 2)[: m // 2]
    ac = ac * m / (m - np.arange(ac.size))  # per overlapping sample
    lags = np.flatnonzero(ac[: n // 4 + 1] > 0.9 * ac[0])  # candidates; equality decides
    for lag in lags[lags >= 16]:
        p = int(lag)
        if np.max(np.abs(u[n - p :] - u[n - 2 * p : n - p])) <= tol:
            start = n - 2 * p
            while start - p >= 0 and np.max(np.abs(u[start - p : start] - u[n - p :])) <= tol:
                start -= p
            return start, p
    return None


def _linear(rec: dict[str, Any], plots: list[Any] | None = None) -> dict[str, Any]:
    u, y, ts = rec['u_v'], rec['y_m'], rec['sample_period_s']
    exc = rec['excitation'] or {}
    skip = int(math.ceil(rec['ramp_in_s'] / ts - 1e-9))
    band = None
    if rec['signal'] in ('multisine', 'random_phase') and exc:
        per = round(float(exc['period_s']) / ts)
        first = (int(math.ceil(skip / per - 1e-9)) + 1) * per  # ramp, then one period
        whole = first + ((u.size - first) // per) * per
        if whole - first < 2 * per:
            raise IdentificationError(
                f'{rec["path"]}: {u.size} samples hold {max(whole - first, 0) // per} whole '
                f'periods of {per} samples after the ramp-in and one transient period; need 2'
            )
        u, y = u[first:whole], y[first:whole]
        resp = frequency_response(u, y, ts, nperseg=per, window='boxcar')
        band = (float(exc['f_min_hz']), float(exc['f_max_hz']))
    elif (
        not exc
        and (found := periodic_part(u)) is not None
        and (u.size - found[0]) >= (3 * found[1])
    ):
        first, per = found[0] + found[1], found[1]  # one period of transient dropped
        whole = first + ((u.size - first) // per) * per
        u, y = u[first:whole], y[first:whole]
        resp = frequency_response(u, y, ts, nperseg=per, window='boxcar')
    else:
        u, y = u[skip:], y[skip:]
        if u.size < MIN_SAMPLES:
            raise IdentificationError(
                f'{rec["path"]}: {u.size} samples after the ramp-in, need {MIN_SAMPLES}'
            )
        resp = frequency_response(u, y, ts)
        if exc and 'f_min_hz' in exc and rec['signal'] == 'chirp':
            band = (float(exc['f_min_hz']), float(exc['f_max_hz']))
    try:
        fit = fit_resonance(
            resp.freq_hz,
            resp.response_m_per_v,
            resp.coherence,
            ts,
            band_hz=band,
            window_enbw_bins=resp.window_enbw_bins,
        )
    except ValueError as err:
        raise IdentificationError(f'{rec["path"]}: {err}') from None
    second = second_mode_check(
        resp.freq_hz,
        resp.response_m_per_v,
        resp.coherence,
        fit,
        window_enbw_bins=resp.window_enbw_bins,
    )
    worst = second.two_mode_rms_error_db if second.demanded else fit.rms_error_db
    if not worst <= MAX_FIT_ERROR_DB:
        raise IdentificationError(
            f'{rec["path"]}: the resonance fit misses the measured response by {worst:.3g} dB '
            f'RMS over {fit.band_hz[0]:g}..{fit.band_hz[1]:g} Hz (at most {MAX_FIT_ERROR_DB:g} '
            'dB is a fit): not a resonance this model describes, or an excitation that does '
            'not reach it'
        )
    if plots is not None:
        plots.append(('bode', resp, fit))
    out = {
        'bag': rec['path'],
        'natural_frequency_hz': fit.natural_frequency_hz,
        'natural_frequency_ci_hz': list(fit.natural_frequency_ci_hz),
        'damping_ratio': fit.damping_ratio,
        'damping_ratio_ci': list(fit.damping_ratio_ci),
        'static_gain_m_per_v': fit.static_gain_m_per_v,
        'static_gain_ci_m_per_v': list(fit.static_gain_ci_m_per_v),
        'delay_s': fit.delay_s,
        'delay_ci_s': list(fit.delay_ci_s),
        'fit_rms_error_db': fit.rms_error_db,
        'fit_max_error_db': fit.max_error_db,
        'band_hz': list(fit.band_hz),
        'points': fit.points,
        'operating_point_v': float(np.mean(u)),
        'second_mode': {
            'demanded': second.demanded,
            'natural_frequency_hz': second.natural_frequency_hz,
            'damping_ratio': second.damping_ratio,
            'relative_gain': second.relative_gain,
            'p_value': second.p_value,
            'one_mode_rms_error_db': second.one_mode_rms_error_db,
            'two_mode_rms_error_db': second.two_mode_rms_error_db,
            'reasons': list(second.reasons),
        },
    }
    if second.demanded:  # the first mode as the two-mode fit has it (the one-mode fit is biased)
        out['one_mode_fit'] = {k: out[k] for k in _MODE_KEYS}
        out['natural_frequency_hz'] = second.first_mode_hz
        out['damping_ratio'] = second.first_damping_ratio
        out['static_gain_m_per_v'] = second.first_static_gain_m_per_v
        out['delay_s'] = second.delay_s
        for k in ('natural_frequency_ci_hz', 'damping_ratio_ci', 'static_gain_ci_m_per_v'):
            out[k] = None  # the intervals are the one-mode fit's
    return out


_MODE_KEYS = (
    'natural_frequency_hz',
    'natural_frequency_ci_hz',
    'damping_ratio',
    'damping_ratio_ci',
    'static_gain_m_per_v',
    'static_gain_ci_m_per_v',
    'delay_s',
)


def _hysteresis(
    sines: list[dict[str, Any]], lin: dict[str, Any] | None, notes: list[str], plots: Any
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    ts = sines[0]['sample_period_s']
    for r in sines[1:]:
        if abs(r['sample_period_s'] / ts - 1.0) > 1e-6:
            raise IdentificationError(
                f'{r["path"]}: sample period {r["sample_period_s"]:g} s, '
                f'{sines[0]["path"]} has {ts:g} s: the sine bags must share one'
            )
    for r in sines:
        if r['u_v'].size < MIN_SAMPLES:
            raise IdentificationError(f'{r["path"]}: {r["u_v"].size} samples, need {MIN_SAMPLES}')
    fit_recs = sines[:-1] if len(sines) > 1 else sines
    held = sines[-1] if len(sines) > 1 else None
    freqs = [float(r['frequency_hz'] or 0.0) for r in fit_recs]
    fit_rate = min(freqs) > 0.0 and max(freqs) >= 1.5 * min(freqs)
    if not fit_rate:
        notes.append(
            'the fitted sine bags do not span two frequencies (ratio >= 1.5): the rate '
            'coefficient is not identified (0)'
        )
    dynamics = None
    if lin:
        d = max(0, int(round(lin['delay_s'] / ts)))
        dynamics = resonance_filter(lin['natural_frequency_hz'], lin['damping_ratio'], d, ts)
    else:
        notes.append('no linear part: the loops are taken as quasi-static')
    try:
        model = fit_pi(
            [(r['u_v'], r['y_m']) for r in fit_recs],
            sample_period_s=ts,
            fit_rate=fit_rate,
            dynamics=dynamics,
            n_operators=N_OPERATORS,
        )
    except ValueError as err:
        raise IdentificationError(f'hysteresis: {err}') from None
    hyst = {
        'bags': [r['path'] for r in fit_recs],
        'frequencies_hz': freqs,
        **model.plant_fields(),
        'small_signal_gain_m_per_v': model.small_signal_gain_m_per_v,
        'fit_rms_error_percent': model.rms_error_percent,
        'fit_max_error_percent': model.max_error_percent,
        'with_dynamics': dynamics is not None,
        'volts': 'amplifier input (the amplifier gain is inside the weights)',
    }
    if plots is not None:
        plots.append(('loop', sines, (model, dynamics)))
    if held is None:
        notes.append('one slow-sine record: the PI model is not validated')
        return hyst, None
    v = validate_pi(model, held['u_v'], held['y_m'], dynamics)
    return hyst, {
        'bag': held['path'],
        'frequency_hz': held['frequency_hz'],
        'rms_error_percent': v.rms_error_percent,
        'max_error_percent': v.max_error_percent,
        'peak_to_peak_m': v.peak_to_peak_m,
    }


#: Play operators of the PI fit (thresholds 0 .. P/2 in steps of P / 40, P the largest
#: peak-to-peak of the fitted commands).
N_OPERATORS = 20


def identify_bags(
    paths: Sequence[str | Path], plots_dir: str | Path | None = None
) -> dict[str, Any]:
    """The linear and hysteresis models the bags support (module notes); JSON-able.

    ``plots_dir``: also write ``bode.png`` (measured response, coherence and the fit) and
    ``hysteresis.png`` (measured and predicted loops) there; their paths go to ``plots``.
    """
    return identify_records([read_record(p) for p in paths], plots_dir)


def make_record(
    u_v: Any, y_m: Any, sample_period_s: float, excitation: Any = None, path: str = '(memory)'
) -> dict[str, Any]:
    """A record as `read_record` gives it, from samples in memory (an offline run).

    ``excitation``: the `ExcitationParameters` (or their ``as_dict()``) that made u, or None.
    """
    u = np.asarray(u_v, dtype=np.float64)
    exc = excitation.as_dict() if hasattr(excitation, 'as_dict') else excitation
    signal = (exc or {}).get('signal') or _guess_signal(u, sample_period_s)
    freq = float(exc['frequency_hz']) if exc else _main_frequency(u, sample_period_s)
    return {
        'path': path,
        'u_v': u,
        'y_m': np.asarray(y_m, dtype=np.float64),
        'sample_period_s': float(sample_period_s),
        'pairing': 'sample',
        'excitation': exc,
        'signal': signal,
        'frequency_hz': freq if signal == 'sine' else None,
        'ramp_in_s': float((exc or {}).get('ramp_in_s', 0.0)),
    }


def identify_records(
    records: Sequence[dict[str, Any]], plots_dir: str | Path | None = None
) -> dict[str, Any]:
    """`identify_bags` on records already read (`read_record`, `make_record`)."""
    records = list(records)
    plots: list[Any] | None = [] if plots_dir is not None else None
    broadband = [r for r in records if r['signal'] in (*BROADBAND, 'broadband')]
    sines = [r for r in records if r['signal'] == 'sine']
    out: dict[str, Any] = {
        'bags': [
            {
                'path': r['path'],
                'signal': r['signal'],
                'samples': int(r['u_v'].size),
                'pairing': r['pairing'],
                'sample_period_s': r['sample_period_s'],
            }
            for r in records
        ],
        'linear': None,
        'hysteresis': None,
        'validation': None,
        'notes': [],
    }
    if broadband:
        out['linear'] = _linear(broadband[0], plots)
        if out['linear']['second_mode']['demanded']:
            out['notes'].append(
                'the data demand a second mode at '
                f'{out["linear"]["second_mode"]["natural_frequency_hz"]:.1f} Hz; the plant '
                'section holds one: the first mode is written'
            )
    else:
        out['notes'].append('no broadband record: the resonance is not identified')
    if sines:
        out['hysteresis'], out['validation'] = _hysteresis(
            sines, out['linear'], out['notes'], plots
        )
    else:
        out['notes'].append('no slow-sine record: the hysteresis is not identified')
    if plots_dir is not None and plots is not None:
        from .identify_figures import write_figures

        out['plots'] = [str(x) for x in write_figures(plots, Path(plots_dir))]
    return out


def plant_section(result: dict[str, Any]) -> dict[str, Any]:
    """``piezo_plant`` parameters of the identified stage (only what was identified)."""
    sec: dict[str, Any] = {}
    lin = result.get('linear')
    if lin:
        ts = result['bags'][0]['sample_period_s']
        sec['sample_period_s'] = float(ts)
        sec['resonance_frequency_hz'] = float(lin['natural_frequency_hz'])
        sec['damping_ratio'] = float(lin['damping_ratio'])
        sec['input_delay_samples'] = max(0, int(round(lin['delay_s'] / ts)))
    hyst = result.get('hysteresis')
    if hyst:
        sec['amplifier_gain'] = 1.0
        sec['hysteresis_thresholds_v'] = [float(x) for x in hyst['hysteresis_thresholds_v']]
        sec['hysteresis_weights_m_per_v'] = [float(x) for x in hyst['hysteresis_weights_m_per_v']]
        sec['hysteresis_linear_gain_m_per_v'] = float(hyst['hysteresis_linear_gain_m_per_v'])
        sec['hysteresis_rate_coefficient_s'] = float(hyst['hysteresis_rate_coefficient_s'])
    return sec


#: design_model.<key> the identification writes (issue 12). The first-order a, b are not
#: written: the tuner derives them from these (``ude-piezo design --tune``, ``--first-order
#: derive``); a controller run without tuning uses the configured ones (default: the paper's).
DESIGN_MODEL_KEYS = (
    'hysteresis_thresholds_v',
    'hysteresis_weights_m_per_v',
    'hysteresis_linear_gain_m_per_v',
    'amplifier_gain',
    'resonance_frequency_hz',
    'damping_ratio',
)


def design_model_section(result: dict[str, Any]) -> dict[str, Any]:
    """The controller's ``design_model`` keys of the identified stage (those identified).

    The same values under the same names as the plant section (the design model's PI model is
    rate independent: the rate coefficient is the plant's only).
    """
    sec = plant_section(result)
    return {k: sec[k] for k in DESIGN_MODEL_KEYS if k in sec}


def config_document(result: dict[str, Any]) -> dict[str, Any]:
    """The YAML mapping ``--write-config`` writes: the plant and the controller's design model."""
    doc: dict[str, Any] = {'piezo_plant': {'ros__parameters': plant_section(result)}}
    dm = design_model_section(result)
    if dm:
        doc['ude_controller'] = {'ros__parameters': {'design_model': dm}}
    return doc
