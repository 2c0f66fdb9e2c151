"""Identification from recorded runs: bags with ``/voltage`` and ``/displacement`` -> a model.

``identify_bags`` reads each bag (ours from ``ude-piezo excite``, or any producer's), pairs the
commands with the measurements, and fits what the records support
(`~ude_piezo_control.analysis.identify`):

- pairing: in a lockstep bag of ours (run info with ``mode: lockstep``) message i of each topic is
  sample i (u_k the command of step k, y_k the measurement read before it); in any other bag each
  ``/displacement`` sample takes the newest ``/voltage`` logged at or before it (the command the
  stage holds), the sample period being the median spacing of ``/displacement``;
- the linear part, from every bag whose excitation is broadband (multisine, random phase, chirp,
  PRBS; for a bag without run info: any bag whose command is not a slow sine): the H1 frequency
  response with its coherence, then the ZOH resonance fit with ~95 % intervals. A multisine is
  analysed over whole periods with a boxcar window (its first period, the transient, dropped);
  the others with Welch's Hann-windowed segments;
- the hysteresis, from bags whose excitation is a slow ``sine``: PI weights by NNLS on the first
  such bag, in the volts the bag records (the amplifier input: the amplifier gain is inside the
  weights, so a plant section written from it has ``amplifier_gain: 1.0``), validated on the
  second one if there is one.

``plant_section`` turns the result into the parameters of a ``piezo_plant`` YAML section.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from ..bag.errors import BagError
from .identify import fit_pi_hysteresis, fit_resonance, frequency_response, validate_pi

FloatArray = NDArray[np.float64]
BROADBAND = ('multisine', 'random_phase', 'chirp', 'prbs')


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
    return {
        'path': str(root),
        'u_v': u,
        'y_m': y,
        'sample_period_s': ts,
        'pairing': pairing,
        'excitation': exc,
        'signal': (exc or {}).get('signal') or _guess_signal(u, ts),
    }


def _guess_signal(u: FloatArray, ts: float) -> str:
    """A bag without run info: 'sine' when one spectral line below 100 Hz dominates."""
    x = u - np.mean(u)
    if x.size < 16 or not np.any(x):
        return 'unknown'
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    f = np.fft.rfftfreq(x.size, ts)
    k = int(np.argmax(spec[1:])) + 1
    share = float(spec[k] ** 2 / np.sum(spec**2))
    return 'sine' if f[k] < 100.0 and share > 0.5 else 'broadband'


def _linear(rec: dict[str, Any], plots: list[Any] | None = None) -> dict[str, Any]:
    u, y, ts = rec['u_v'], rec['y_m'], rec['sample_period_s']
    exc = rec['excitation'] or {}
    band = None
    if rec['signal'] == 'multisine' and exc:
        per = round(float(exc['period_s']) / ts)
        whole = (u.size // per) * per
        if whole >= 2 * per:  # drop the first period (the start-up transient)
            u, y = u[per:whole], y[per:whole]
            resp = frequency_response(u, y, ts, nperseg=per, window='boxcar')
        else:
            resp = frequency_response(u, y, ts)
        band = (float(exc['f_min_hz']), float(exc['f_max_hz']))
    else:
        resp = frequency_response(u, y, ts)
        if exc and 'f_min_hz' in exc and rec['signal'] == 'chirp':
            band = (float(exc['f_min_hz']), float(exc['f_max_hz']))
    fit = fit_resonance(
        resp.freq_hz,
        resp.response_m_per_v,
        resp.coherence,
        ts,
        band_hz=band,
        window_enbw_bins=resp.window_enbw_bins,
    )
    if plots is not None:
        plots.append(('bode', resp, fit))
    return {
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
    }


def identify_bags(
    paths: Sequence[str | Path], plots_dir: str | Path | None = None
) -> dict[str, Any]:
    """The linear and hysteresis models the bags support (module notes); JSON-able.

    ``plots_dir``: also write ``bode.png`` (measured response, coherence and the fit) and
    ``hysteresis.png`` (measured and predicted loops) there; their paths go to ``plots``.
    """
    records = [read_record(p) for p in paths]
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
        'linear': _linear(broadband[0], plots) if broadband else None,
        'hysteresis': None,
        'validation': None,
        'notes': [],
    }
    if not broadband:
        out['notes'].append('no broadband record: the resonance is not identified')
    if sines:
        model = fit_pi_hysteresis(sines[0]['u_v'], sines[0]['y_m'])
        out['hysteresis'] = {
            'bag': sines[0]['path'],
            **model.plant_fields(),
            'fit_rms_error_percent': model.rms_error_percent,
            'fit_max_error_percent': model.max_error_percent,
            'volts': 'amplifier input (the amplifier gain is inside the weights)',
        }
        if plots is not None:
            plots.append(('loop', sines, model))
        if len(sines) > 1:
            v = validate_pi(model, sines[1]['u_v'], sines[1]['y_m'])
            out['validation'] = {
                'bag': sines[1]['path'],
                'rms_error_percent': v.rms_error_percent,
                'max_error_percent': v.max_error_percent,
            }
        else:
            out['notes'].append('one slow-sine record: the PI model is not validated')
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
        sec['hysteresis_rate_coefficient_s'] = 0.0
    return sec
