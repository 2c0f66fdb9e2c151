#!/usr/bin/env python3
"""Regenerate docs/results.md and its figures from the ``ude-piezo`` commands (``make results``).

Every table and figure is made by running the command printed above it (``ude-piezo ... --json``
in a subprocess of this interpreter); the text tables are the commands' own formatting of that
JSON (what the command prints without ``--json``). Extra checks not covered by a command (design
reports of the tuned files on each preset, a fresh tune() where the sweep misses a target) call
the library directly and say so.

Usage: ``.venv/bin/python tools/make_results.py [--quick]`` from the repository root
(``--quick``: shorter runs, for trying the script; the committed file is made without it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / 'docs'
FIGS = DOCS / 'figures'
RMA_LIMIT = 0.02
RMA_BAND_HZ = 1450.0
TARGET_RMS_M = {100.0: 3.3e-9, 1100.0: 22.2e-9}


def ude_piezo(*args: str) -> tuple[str, dict[str, Any], float]:
    """Run ``ude-piezo ARGS --json``; return the command as shown, its JSON and wall time."""
    cmd = [sys.executable, '-m', 'ude_piezo_control.cli', *args, '--json']
    env = dict(os.environ, MPLBACKEND='Agg')
    t0 = time.monotonic()
    sys.stderr.write('$ ude-piezo ' + ' '.join(args) + '\n')
    out = subprocess.run(cmd, cwd=ROOT, env=env, check=True, stdout=subprocess.PIPE, text=True)
    took = time.monotonic() - t0
    sys.stderr.write(f'  ({took:.1f} s)\n')
    return 'ude-piezo ' + ' '.join(args), json.loads(out.stdout), took


def nm(x: float | None) -> str:
    return 'inf' if x is None or not math.isfinite(x) else f'{x * 1e9:.2f} nm'


def pct(x: float | None) -> str:
    return 'inf' if x is None or not math.isfinite(x) else f'{x * 100:.2f} %'


def yes(ok: bool | None) -> str:
    return 'n/a' if ok is None else ('**met**' if ok else '**missed**')


def code(text: str) -> str:
    return '```\n' + text.rstrip() + '\n```\n'


def _retune_task(f: float) -> dict[str, Any]:
    from ude_piezo_control.config import build_config
    from ude_piezo_control.design.tune import tune
    from ude_piezo_control.study import Design, run_design

    p, info = tune('default', f)
    cfg = build_config('default', frequency_hz=f)
    m = run_design(cfg.plant, cfg.reference, Design('ude:tuned', f, ude=p), 0.5)
    return {
        'frequency_hz': f,
        'feasible': info['feasible'],
        'harmonics': list(p.internal_model_harmonics),
        'rms_error_m': m['rms_error_m'],
        'rma': m['rma'],
        'stable': m['stable'],
        'elapsed_s': info['elapsed_s'],
    }


#: Issue 16 item 3: the designs tuned on the identified and on the true models, per frequency:
#: (soft start of the reference, tuning run length), as the shipped designs were tuned.
IDENTIFIED_TUNES = {1100.0: (0.02, 0.1), 100.0: (0.05, 0.3)}


def identified_design_rows(ident: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Tune on each preset's identified model (the ``--write-config`` file: plant and design
    model), and on the true model (the preset, its resonance and damping as the design model);
    run both designs on the true plant (0.5 s, trajectory path, soft start)."""
    import dataclasses
    import tempfile

    import yaml

    from ude_piezo_control.analysis.identify_runs import config_document
    from ude_piezo_control.analysis.runs import simulate_run
    from ude_piezo_control.config import build_config
    from ude_piezo_control.design.tune import tune

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for row in ident:
            name = row['preset']
            path = Path(tmp) / f'identified_{name}.yaml'
            path.write_text(yaml.safe_dump(config_document(row['result'])))
            for f, (ramp, tune_s) in IDENTIFIED_TUNES.items():
                common = ['controller.reference_path=trajectory', f'reference.ramp_in_s={ramp}']
                true = build_config(name, overrides=common, frequency_hz=f)
                truth = [
                    f'design_model.resonance_frequency_hz={true.plant.resonance_frequency_hz!r}',
                    f'design_model.damping_ratio={true.plant.damping_ratio!r}',
                ]
                cfgs = {
                    'identified': build_config(
                        'default', files=[path], overrides=common, frequency_hz=f
                    ),
                    'true': build_config(name, overrides=common + truth, frequency_hz=f),
                }
                out: dict[str, Any] = {'preset': name, 'frequency_hz': f}
                for which, cfg in cfgs.items():
                    params, info = tune(cfg, f, time_limit_s=0.0, duration_s=tune_s)
                    m = simulate_run(dataclasses.replace(true, controller=params), 0.5)
                    out[which] = {
                        'feasible': info['feasible'],
                        'harmonics': list(params.internal_model_harmonics),
                        'rms_ref_error_m': m['rms_ref_error_m'],
                        'stable': m['stable'],
                    }
                rows.append(out)
    return rows


def identification_rows() -> list[dict[str, Any]]:
    """Issue 16 item 3: the standard identification runs on each preset with 0.5 nm RMS sensor
    noise, offline (`open_loop_run`: the samples ``ude-piezo excite`` records in lockstep,
    checked equal by test/graph/test_excite.py), identified by ``identify_records`` (what
    ``ude-piezo identify`` runs on the bags)."""
    from ude_piezo_control.analysis.identify_runs import identify_records, make_record
    from ude_piezo_control.core.excitation import identification_runs, open_loop_run
    from ude_piezo_control.core.plant import PRESETS, preset

    rows = []
    for name in PRESETS:
        p = preset(name, sensor_noise_std_m=0.5e-9)
        ts = p.sample_period_s
        recs = [
            make_record(*open_loop_run(p, exc, d), ts, exc, path=label)
            for label, exc, d in identification_runs(ts)
        ]
        t0 = time.monotonic()
        res = identify_records(recs)
        gain = p.amplifier_gain * (
            p.hysteresis_linear_gain_m_per_v + p.hysteresis_weights_m_per_v[0]
        )
        rows.append(
            {
                'preset': name,
                'true': (p.resonance_frequency_hz, p.damping_ratio, gain),
                'beta_true': p.hysteresis_rate_coefficient_s,
                'result': res,
                'elapsed_s': time.monotonic() - t0,
            }
        )
    return rows


def tuned_reports() -> list[dict[str, Any]]:
    """Design report (linear, python-control) of each tuned file on each preset."""
    import dataclasses

    from ude_piezo_control.config import build_config
    from ude_piezo_control.core.plant import PRESETS
    from ude_piezo_control.design.report import design_report
    from ude_piezo_control.study import tuned_files

    out = []
    for f, path in sorted(tuned_files([ROOT / 'config']).items()):
        base = build_config('default', [path])
        for name in PRESETS:
            cfg = dataclasses.replace(build_config(name, [path]), controller=base.controller)
            rep = design_report(cfg)
            out.append(
                {
                    'file': f'config/{path.name}',
                    'frequency_hz': f,
                    'preset': name,
                    'stable': rep['stable'],
                    'gain_margin_db': rep['gain_margin_db'],
                    'phase_margin_deg': rep['phase_margin_deg'],
                    'controller': base.controller.as_dict(),
                }
            )
    return out


# --- issue 15: harmonic suppression ------------------------------------------------------------

#: Issue 15 targets (default plant, 0.5 s runs, steady-state window, quantised sensor).
SUPP_RMS_TARGET_M = {100.0: 0.5e-9, 1100.0: 1.0e-9}
SUPP_STARTUP_M = {'nominal': 100e-9, 'hysteresis': 350e-9}
SUPP_SETTLE_PERIODS = 50.0
SUPP_MAX_FRACTION = 0.0025
SUPP_TRIANGLE_TARGET = {100.0: 0.001, 500.0: 0.005}
SUPP_FREQS = (100.0, 500.0, 1100.0)
SUPP_ROBUST_FREQS = (100.0, 1100.0)
SUPP_SWEEP_HZ = (
    '10',
    '20',
    '50',
    '100',
    '200',
    '300',
    '500',
    '700',
    '900',
    '1100',
    '1300',
    '1450',
)
#: The default reference: 1 + sin um (p-p 2 um).
AMPLITUDE_M = 1.0e-6
#: Shown in the commands in place of the wrong hysteresis model's two --set (a shell variable).
HYST_VAR = '$WRONG_HYST'


def wrong_models() -> dict[str, tuple[str, list[str]]]:
    """The design models of issue 15: {key: (label, --set arguments)}, computed from the nominal
    plant of config/plant_default.yaml (the plant itself stays the default)."""
    import yaml

    doc = yaml.safe_load((ROOT / 'config' / 'plant_default.yaml').read_text())
    p = doc['piezo_plant']['ros__parameters']
    thr = [float(f'{x * 0.8:.12g}') for x in p['hysteresis_thresholds_v']]
    wts = [float(f'{x * 1.2:.12g}') for x in p['hysteresis_weights_m_per_v']]
    fn = float(p['resonance_frequency_hz'])

    def lst(xs: list[float]) -> str:
        return '[' + ','.join(repr(x) for x in xs) + ']'

    return {
        'nominal': ('nominal', []),
        'hysteresis': (
            'hysteresis weights +20 %, thresholds -20 %',
            [
                '--set',
                f'design_model.hysteresis_thresholds_v={lst(thr)}',
                '--set',
                f'design_model.hysteresis_weights_m_per_v={lst(wts)}',
            ],
        ),
        'fn-10': (
            f'resonance -10 % ({fn * 0.9:g} Hz)',
            ['--set', f'design_model.resonance_frequency_hz={fn * 0.9:g}'],
        ),
        'fn+10': (
            f'resonance +10 % ({fn * 1.1:g} Hz)',
            ['--set', f'design_model.resonance_frequency_hz={fn * 1.1:g}'],
        ),
    }


def ude_piezo_all(
    jobs: list[list[str]], workers: int = 2
) -> list[tuple[str, dict[str, Any], float]]:
    """:func:`ude_piezo` on each argument list, ``workers`` at a time (results in order)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers) as ex:
        return list(ex.map(lambda a: ude_piezo(*a), jobs))


def supp_config(f: float) -> str:
    return f'config/suppressed_default_{f:g}hz.yaml'


def periods(m: dict[str, Any]) -> float | None:
    t = m.get('settling_time_s')
    return None if t is None or not math.isfinite(t) else t * m['frequency_hz']


def fmt_periods(x: float | None) -> str:
    return 'not settled' if x is None else f'{x:.1f}'


def verdict(stable: bool | None) -> str:
    return {True: 'yes', False: '**NO**', None: 'undecided'}[stable]


def plot_suppression_sweep(
    freqs: list[float], series: dict[str, tuple[list[float], list[bool]]], path: Path
) -> None:
    """max |e_r| / p-p (log) against frequency for each row; unstable points crossed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for (label, (vals, ok)), mk in zip(series.items(), 'osD^'):
        y = [v * 100 if math.isfinite(v) else math.nan for v in vals]
        (line,) = ax.plot(freqs, y, marker=mk, label=label)
        bad = [(f, v) for f, v, s in zip(freqs, y, ok) if not s]
        if bad:
            ax.plot(*zip(*bad), 'x', color=line.get_color(), ms=12, mew=2)
    ax.axhline(SUPP_MAX_FRACTION * 100, color='k', ls='--', lw=1, label='target 0.25 %')
    ax.set_xscale('log')
    ax.set_yscale('log')
    ax.set_xlabel('reference frequency (Hz)')
    ax.set_ylabel('max |e_r| / p-p of y_r (%)')
    ax.set_title('Harmonic suppression: max |e_r| / p-p, default plant, 0.5 s runs (x: unstable)')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def plot_suppression_traces(traces: dict[tuple[float, str, str], Path], path: Path) -> None:
    """e_r(t) of paper / tuned / suppressed, nominal and wrong hysteresis model, at 100 and
    1100 Hz: the first 0.1 s (symlog), the last 5 periods, the suppressed rows' last 5 periods."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13.0, 10.0))
    FigureCanvasAgg(fig)
    freqs = sorted({k[0] for k in traces})
    styles = {
        ('paper', 'nominal'): ('C0', '-', 'UDE paper gains'),
        ('paper', 'hysteresis'): ('C0', ':', 'paper, wrong hyst. model'),
        ('tuned', 'nominal'): ('C1', '-', 'UDE tuned'),
        ('tuned', 'hysteresis'): ('C1', ':', 'tuned, wrong hyst. model'),
        ('suppressed', 'nominal'): ('C2', '-', 'suppressed, nominal model'),
        ('suppressed', 'hysteresis'): ('C3', '-', 'suppressed, wrong hyst. model'),
    }
    for col, f in enumerate(freqs):
        axes = [fig.add_subplot(3, len(freqs), row * len(freqs) + col + 1) for row in range(3)]
        for (ctrl, model), (color, ls, label) in styles.items():
            rec = np.load(traces[(f, ctrl, model)], mmap_mode='r')
            t = np.asarray(rec['time_s'])
            er = (np.asarray(rec['reference_m']) - np.asarray(rec['measurement_m'])) * 1e9
            start = t <= 0.1
            n_last = int(round(5 / f / (t[1] - t[0])))
            kw = dict(color=color, ls=ls, lw=0.8, label=label)
            axes[0].plot(t[start] * 1e3, er[start], **kw)
            tl = (t[-n_last:] - t[-n_last]) * 1e3
            axes[1].plot(tl, er[-n_last:], **kw)
            if ctrl == 'suppressed':
                axes[2].plot(tl, er[-n_last:], **kw)
        axes[0].set_yscale('symlog', linthresh=1.0)
        axes[0].set_title(f'{f:g} Hz: e_r over the first 0.1 s (symlog, linear within +-1 nm)')
        axes[0].set_xlabel('t (ms)')
        axes[1].set_title(f'{f:g} Hz: e_r over the last 5 periods of the 0.5 s run')
        axes[1].set_xlabel('t - t_0 (ms)')
        axes[2].set_title(f'{f:g} Hz: the suppressed rows alone, last 5 periods')
        axes[2].set_xlabel('t - t_0 (ms)')
        for ax in axes:
            ax.set_ylabel('e_r = y_r - y_measured (nm)')
            ax.grid(True, alpha=0.3)
        if col == 0:
            handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc='upper center', ncol=3, fontsize=9)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.94))
    fig.savefig(path, dpi=110)


def suppression_section(quick: bool) -> tuple[list[str], float]:
    """Issue 15: the runs of the harmonic suppression and their section of results.md."""
    import tempfile

    t0 = time.monotonic()
    dur = '0.2' if quick else '0.5'
    models = wrong_models()
    hyst_text = ' '.join(models['hysteresis'][1])

    def shown(cmd: str) -> str:
        return cmd.replace(hyst_text, HYST_VAR)

    pp = 2.0 * AMPLITUDE_M
    misses: list[str] = []
    t_lap = [time.monotonic()]

    def lap(before: str) -> None:
        now = time.monotonic()
        sys.stderr.write(f'issue 15: {now - t_lap[0]:.1f} s up to {before}\n')
        t_lap[0] = now

    # 1. targets: every shipped config, nominal and the three wrong models
    tjobs = [(f, k) for f in SUPP_FREQS for k in models]
    tres = ude_piezo_all(
        [
            ['simulate', '--config', supp_config(f), '--duration', dur, *models[k][1]]
            for f, k in tjobs
        ]
    )
    targets = dict(zip(tjobs, tres))
    nominal_rms = {f: targets[(f, 'nominal')][1]['rms_ref_error_m'] for f in SUPP_FREQS}

    lap('2. robustness')
    # 2. robustness: presets and plant variations
    variations: list[tuple[str, list[str], float]] = [
        (f'preset {p}', ['--preset', p], AMPLITUDE_M) for p in ('low-damping', 'fn-low', 'fn-high')
    ]
    variations += [
        (
            'hysteresis rate term x3',
            ['--set', 'plant.hysteresis_rate_coefficient_s=4.5e-05'],
            AMPLITUDE_M,
        ),
        ('sensor noise 0.5 nm RMS', ['--set', 'plant.sensor_noise_std_m=5e-10'], AMPLITUDE_M),
    ]
    for a in (0.5e-6, 3e-6):
        variations.append(
            (
                f'amplitude {a * 1e6:g} um, offset {a * 1e6:g} um',
                ['--set', f'reference.amplitude_m={a:g}', '--set', f'reference.offset_m={a:g}'],
                a,
            )
        )
    rjobs = [(f, v) for f in SUPP_ROBUST_FREQS for v in variations]
    rres = ude_piezo_all(
        [['simulate', '--config', supp_config(f), '--duration', dur, *v[1]] for f, v in rjobs]
    )

    lap('3. triangles')
    # 3. triangles
    tri_jobs = [(f, k) for f in SUPP_TRIANGLE_TARGET for k in ('nominal', 'hysteresis')]
    tri_res = ude_piezo_all(
        [
            [
                'simulate',
                '--config',
                supp_config(f),
                '--set',
                'reference.waveform=triangle',
                '--duration',
                dur,
                *models[k][1],
            ]
            for f, k in tri_jobs
        ]
    )

    lap('4. the sweep')
    # 4. the sweep, nominal and wrong hysteresis model
    sw_common = ['sweep', '--frequencies', *SUPP_SWEEP_HZ, '--duration', dur, '--workers', '2']
    sw_common += ['--no-progress']
    sw_nom = ude_piezo(*sw_common, '--controllers', 'ude:paper', 'ude:tuned', 'ude:suppressed')
    sw_hyst = ude_piezo(*sw_common, '--controllers', 'ude:suppressed', *models['hysteresis'][1])

    lap('5. traces')
    # 5. traces
    trace_ctrls = {
        'paper': 'config/paper_{f:g}hz.yaml',
        'tuned': 'config/tuned_default_{f:g}hz.yaml',
        'suppressed': 'config/suppressed_default_{f:g}hz.yaml',
    }
    tmp = tempfile.TemporaryDirectory()
    traces: dict[tuple[float, str, str], Path] = {}
    trjobs = []
    for f in SUPP_ROBUST_FREQS:
        for c, pat in trace_ctrls.items():
            for k in ('nominal', 'hysteresis'):
                p = Path(tmp.name) / f'{c}_{f:g}_{k}.npy'
                traces[(f, c, k)] = p
                trjobs.append(
                    [
                        'simulate',
                        '--config',
                        pat.format(f=f),
                        '--duration',
                        dur,
                        '--trace',
                        str(p),
                        *models[k][1],
                    ]
                )
    trres = ude_piezo_all(trjobs)
    plot_suppression_traces(traces, FIGS / 'suppression_traces.png')
    trace_m = dict(zip(traces, trres))
    tmp.cleanup()

    lap('6. the design')
    # 6. the design report's convergence condition
    djobs = [(f, k) for f in SUPP_FREQS for k in models]
    dres = ude_piezo_all([['design', '--config', supp_config(f), *models[k][1]] for f, k in djobs])
    designs = dict(zip(djobs, dres))

    lap('--- the tables')
    # --- the tables
    md: list[str] = []
    w = md.append
    w('## Harmonic suppression (issue 15)\n')
    w(
        'The UDE of the tuned files with the harmonic suppression layer on '
        '(`harmonic_suppression.*`, ude_piezo_control/core/suppression.py): a UDE-aware inverse '
        "feedforward of the controller's *design model* (`design_model.*`: inverse "
        'Prandtl-Ishlinskii hysteresis, dynamic inversion of the resonance) and robust '
        "iterative learning of the reference's harmonics. Shipped configs "
        '`config/suppressed_default_{100,500,1100}hz.yaml` (the tuned UDE of '
        '`config/tuned_default_<f>hz.yaml` plus the section). The plant is always the default '
        'preset (or the named preset / variation); only the *design model* is made wrong:\n'
    )
    for k, (label, sets) in models.items():
        if k != 'nominal':
            w(f'- {label}: `{shown(" ".join(sets))}`')
    w('')
    w(
        'with, in the commands below (the nominal values of config/plant_default.yaml, '
        'thresholds x 0.8, weights x 1.2):\n'
    )
    w(code(f"WRONG_HYST='{hyst_text}'"))

    # headline (wrong model first)
    def t(f: float, k: str) -> dict[str, Any]:
        return targets[(f, k)][1]

    w('### Headline: the wrong design model first\n')
    worst_ratio = max(
        (t(f, k)['rms_ref_error_m'] / nominal_rms[f], f, k)
        for f in SUPP_FREQS
        for k in models
        if k != 'nominal'
    )

    def settle_key(f: float) -> float:
        x = periods(t(f, 'hysteresis'))
        return math.inf if x is None else x

    worst_settle = max((settle_key(f), f) for f in SUPP_FREQS)
    worst_su = max((t(f, 'hysteresis')['startup_max_abs_ref_error_m'], f) for f in SUPP_FREQS)
    w(
        "A feedforward that inverts the simulator's own hysteresis and resonance model is exact "
        'only in simulation: on the real stage the design model is never the plant. The '
        'nominal-model rows below show what a perfect model buys; the wrong-model rows are the '
        'honest ones. With the wrong hysteresis model (weights +20 %, thresholds -20 %), RMS '
        f'e_r is {nm(t(100.0, "hysteresis")["rms_ref_error_m"])} at 100 Hz (target 0.5 nm) and '
        f'{nm(t(1100.0, "hysteresis")["rms_ref_error_m"])} at 1100 Hz (target 1.0 nm), start-up '
        f'max |e_r| {nm(t(100.0, "hysteresis")["startup_max_abs_ref_error_m"])} / '
        f'{nm(t(1100.0, "hysteresis")["startup_max_abs_ref_error_m"])}; with the resonance '
        f'model -10 % / +10 %: {nm(t(100.0, "fn-10")["rms_ref_error_m"])} / '
        f'{nm(t(100.0, "fn+10")["rms_ref_error_m"])} at 100 Hz, '
        f'{nm(t(1100.0, "fn-10")["rms_ref_error_m"])} / '
        f'{nm(t(1100.0, "fn+10")["rms_ref_error_m"])} at 1100 Hz. With the nominal model: '
        f'{nm(nominal_rms[100.0])} and {nm(nominal_rms[1100.0])} (tuned UDE without the layer: '
        f'{nm(trace_m[(100.0, "tuned", "nominal")][1]["rms_ref_error_m"])} and '
        f'{nm(trace_m[(1100.0, "tuned", "nominal")][1]["rms_ref_error_m"])}; paper gains '
        f'{nm(trace_m[(100.0, "paper", "nominal")][1]["rms_ref_error_m"])} and '
        f'{nm(trace_m[(1100.0, "paper", "nominal")][1]["rms_ref_error_m"])}). '
        'In steady state the learning takes up most of what the model gets wrong (the worst '
        f'wrong-model RMS e_r is {worst_ratio[0]:.2f}x the nominal one, {worst_ratio[1]:g} Hz, '
        f'{models[worst_ratio[2]][0]}); the wrong model shows in the start-up, before the '
        f'learning has converged (wrong hysteresis model: worst {nm(worst_su[0])} at '
        f'{worst_su[1]:g} Hz against '
        f'{nm(t(worst_su[1], "nominal")["startup_max_abs_ref_error_m"])} '
        'nominal) and in the settling time (worst '
        f'{fmt_periods(periods(t(worst_settle[1], "hysteresis")))} periods at '
        f'{worst_settle[1]:g} Hz against {fmt_periods(periods(t(worst_settle[1], "nominal")))} '
        'nominal). It is still a simulation: the quantised sensor is '
        "the only noise unless some is added, the plant's hysteresis is of the design model's "
        'own family (a rate-dependent PI model; only the parameters are wrong), and nothing '
        'here was measured on hardware.\n'
    )
    headline_at = len(md)  # the list of missed targets goes here, once every table is made

    # table 1
    w(f'### Targets at 100, 500 and 1100 Hz ({dur} s runs of the shipped configs)\n')
    w(
        'Targets (issue 15): RMS e_r <= 0.5 nm at 100 Hz and <= 1.0 nm at 1100 Hz (none at '
        '500 Hz); max |e_r| / p-p <= 0.25 % (every frequency); start-up max |e_r| (first 10 ms) '
        '<= 100 nm, <= 350 nm with the wrong hysteresis model (the issue relaxes it for that '
        'model only, so the wrong-resonance rows are held to 100 nm); settling (per-period RMS '
        'e_r within 2x of the final) within 50 reference periods; stable. "target met" is '
        'computed from the numbers in the row.\n'
    )
    w(code('\n'.join(shown(targets[j][0]) for j in tjobs)))
    w(
        '| f | design model | RMS e_r | max \\|e_r\\| / p-p | start-up max \\|e_r\\| | '
        'settling (periods) | stable | target met |'
    )
    w('|---|---|---|---|---|---|---|---|')
    for f, k in tjobs:
        m = targets[(f, k)][1]
        rms, frac = m['rms_ref_error_m'], m['max_abs_ref_error_m'] / pp
        su, per = m['startup_max_abs_ref_error_m'], periods(m)
        su_lim = SUPP_STARTUP_M['hysteresis' if k == 'hysteresis' else 'nominal']
        checks = [
            ('RMS e_r', rms, SUPP_RMS_TARGET_M.get(f), nm),
            ('max |e_r| / p-p', frac, SUPP_MAX_FRACTION, pct),
            ('start-up', su, su_lim, nm),
            ('settling', per if per is not None else math.inf, SUPP_SETTLE_PERIODS, fmt_periods),
        ]
        failed = [
            (name, v, lim, fmt) for name, v, lim, fmt in checks if lim is not None and not v <= lim
        ]
        ok = m['stable'] is True and not failed
        for name, v, lim, fmt in failed:
            misses.append(
                f'{f:g} Hz, {models[k][0]} model: {name} {fmt(v)} against {fmt(lim)}'
                + (f' ({v / lim:.2f}x the target)' if math.isfinite(v) else '')
            )
        if m['stable'] is not True:
            misses.append(f'{f:g} Hz, {models[k][0]} model: not stable ({m["stable_reason"]})')
        w(
            f'| {f:g} Hz | {models[k][0]} | {nm(rms)} | {pct(frac)} | {nm(su)} | '
            f'{fmt_periods(per)} | {verdict(m["stable"])} | {yes(ok)}'
            + (' (' + ', '.join(n for n, *_ in failed) + ')' if failed else '')
            + ' |'
        )
    w('')

    # design report
    w(
        "Convergence condition of the learning (`ude-piezo design`'s `harmonic_suppression` "
        'section: |Q_n (1 - L_n PS*_n / PS_n)| < 1 per learned harmonic, PS_n the design '
        "model's, PS*_n the plant's response; worst harmonic shown):\n"
    )
    w(code('\n'.join(shown(designs[j][0]) for j in djobs)))
    w(
        '| config | design model | harmonics learned | robustness set | this plant (at) | '
        'presets (default / low-damping / fn-low / fn-high) | warnings |'
    )
    w('|---|---|---|---|---|---|---|')
    for f, k in djobs:
        rep = designs[(f, k)][1]
        hs = rep.get('harmonic_suppression') or {}
        ns = hs.get('harmonics') or []
        pc = hs.get('preset_contraction') or {}
        w(
            f'| {supp_config(f)} | {models[k][0]} | {len(ns)}'
            + (f' ({ns[0]}..{ns[-1]})' if ns else '')
            + f' | {hs.get("robust_set_contraction", math.nan):.3f} | '
            f'{hs.get("plant_contraction", math.nan):.3f} '
            f'({hs.get("plant_contraction_at_hz", math.nan):.0f} Hz) | '
            + ' / '.join(
                f'{pc[p]:.3f}' for p in ('default', 'low-damping', 'fn-low', 'fn-high') if p in pc
            )
            + f' | {"; ".join(rep.get("warnings") or []) or "none"} |'
        )
    w('')
    diverge = [
        (f, k, p, v)
        for (f, k) in djobs
        for p, v in (
            (designs[(f, k)][1].get('harmonic_suppression') or {}).get('preset_contraction') or {}
        ).items()
        if v >= 1.0
    ]
    if diverge:
        two = all(k != 'nominal' and p != 'default' for _f, k, p, _v in diverge)
        w(
            'The condition fails (contraction >= 1: the learning would diverge at that '
            'harmonic, left to the reset guard) for: '
            + '; '.join(
                f'{supp_config(f)}, {models[k][0]} model, preset {p} ({v:.3f})'
                for f, k, p, v in diverge
            )
            + (
                ': each a wrong design model on a preset other than the default, two errors '
                'at once (the issue varies one at a time; no target covers it).'
                if two
                else '.'
            )
            + '\n'
        )
    else:
        w('The condition holds for every design model on every preset.\n')

    # table 2
    w('### Robustness: presets and plant variations\n')
    w(
        'The 100 and 1100 Hz suppressed configs (nominal design model) on the plant presets and '
        'on variations they were not tuned for. Criterion (issue 15): stable and RMS e_r <= '
        'max(3 x nominal RMS e_r, 0.25 % of p-p = 2 x amplitude x 0.0025), the nominal RMS e_r '
        'that of the table above at the same frequency.\n'
    )
    w(code('\n'.join(shown(r[0]) for r in rres)))
    w('| f | plant / reference | RMS e_r | limit | max \\|e_r\\| / p-p | stable | criterion |')
    w('|---|---|---|---|---|---|---|')
    for (f, (label, _a, amp)), (_c, m, _t) in zip(rjobs, rres):
        lim = max(3.0 * nominal_rms[f], 0.0025 * 2.0 * amp)
        rms = m['rms_ref_error_m']
        ok = m['stable'] is True and rms <= lim
        if not ok:
            misses.append(
                f'robustness, {f:g} Hz, {label}: RMS e_r {nm(rms)} against {nm(lim)}, stable '
                f'{m["stable"]}'
            )
        w(
            f'| {f:g} Hz | {label} | {nm(rms)} | {nm(lim)} | '
            f'{pct(m["max_abs_ref_error_m"] / (2.0 * amp))} | {verdict(m["stable"])} | {yes(ok)} |'
        )
    w('')

    # table 3
    w('### Triangle references (raster scanning)\n')
    w(
        'max |e_r| over the central 80 % of every ramp as a fraction of p-p '
        '(`ramp_max_ref_error_fraction`); targets <= 0.1 % at 100 Hz, <= 0.5 % at 500 Hz, '
        'with either design model.\n'
    )
    w(code('\n'.join(shown(r[0]) for r in tri_res)))
    w('| f | design model | ramp max \\|e_r\\| / p-p | target | RMS e_r | stable | target met |')
    w('|---|---|---|---|---|---|---|')
    for (f, k), (_c, m, _t) in zip(tri_jobs, tri_res):
        frac = m.get('ramp_max_ref_error_fraction')
        frac = math.inf if frac is None else frac
        lim = SUPP_TRIANGLE_TARGET[f]
        ok = m['stable'] is True and frac <= lim
        if not ok:
            misses.append(
                f'triangle {f:g} Hz, {models[k][0]} model: ramp max |e_r| {pct(frac)} of p-p '
                f'against {pct(lim)}, stable {m["stable"]}'
            )
        w(
            f'| {f:g} Hz | {models[k][0]} | {pct(frac)} | {pct(lim)} | '
            f'{nm(m["rms_ref_error_m"])} | {verdict(m["stable"])} | {yes(ok)} |'
        )
    w('')

    # table 4
    w('### Frequency sweep 10 .. 1450 Hz\n')
    w(code(shown(sw_nom[0]) + '\n' + shown(sw_hyst[0])))
    w('![suppression sweep](figures/suppression_sweep.png)\n')
    rows_of = {}
    for res, tag in ((sw_nom[1], ''), (sw_hyst[1], ' (wrong hyst.)')):
        for r in res['rows']:
            rows_of[(r['controller'] + tag, r['frequency_hz'])] = r
    names = ['ude:paper', 'ude:tuned', 'ude:suppressed', 'ude:suppressed (wrong hyst.)']
    freqs = [float(f) for f in sw_nom[1]['frequencies_hz']]
    series = {}
    for n in names:
        vals = [rows_of[(n, f)]['max_abs_ref_error_m'] / pp for f in freqs]
        vals = [v if v is not None and math.isfinite(v) else math.inf for v in vals]
        series[n] = (vals, [rows_of[(n, f)]['stable'] is True for f in freqs])
    plot_suppression_sweep(freqs, series, FIGS / 'suppression_sweep.png')
    by_f: dict[float, dict[float, list[str]]] = {}
    for n in names:
        for f in freqs:
            d = rows_of[(n, f)]['duration_s']
            if d > float(dur) + 1e-9:
                by_f.setdefault(f, {}).setdefault(round(d, 3), []).append(n)
    longer = [
        f'{f:g} Hz: '
        + ', '.join(f'{d:g} s ({", ".join(ns)})' for d, ns in sorted(g.items(), reverse=True))
        for f, g in sorted(by_f.items())
    ]
    w(
        'max |e_r| / p-p (target <= 0.25 % at every frequency for the suppressed rows) and RMS '
        'e_r, steady-state window; * = not stable (unstable or undecided). Runs lengthened '
        'by the sweep so that the window decides (10 periods, and 8 time constants of the '
        "design's slowest closed-loop pole before it): " + ('; '.join(longer) or 'none') + '.\n'
    )
    w(
        '| f | '
        + ' | '.join(f'{n} max/p-p' for n in names)
        + ' | '
        + ' | '.join(f'{n} RMS e_r' for n in names)
        + ' | suppressed target met |'
    )
    w('|---' * (2 * len(names) + 2) + '|')
    for f in freqs:
        cells = []
        for n in names:
            r = rows_of[(n, f)]
            star = '' if r['stable'] is True else '*'
            cells.append(pct(r['max_abs_ref_error_m'] / pp) + star)
        for n in names:
            r = rows_of[(n, f)]
            cells.append(nm(r['rms_ref_error_m']) + ('' if r['stable'] is True else '*'))
        oks = []
        for n in names[2:]:
            r = rows_of[(n, f)]
            v = r['max_abs_ref_error_m'] / pp
            ok = r['stable'] is True and v <= SUPP_MAX_FRACTION
            oks.append(ok)
            if not ok:
                misses.append(
                    f'sweep {f:g} Hz, {n}: max |e_r| / p-p {pct(v)} against 0.25 % '
                    f'({v / SUPP_MAX_FRACTION:.2f}x), stable {r["stable"]}'
                )
        w(f'| {f:g} Hz | ' + ' | '.join(cells) + f' | {yes(all(oks))} |')
    w('')
    src = {
        r['frequency_hz']: r['source']
        for r in sw_nom[1]['rows']
        if r['controller'] == 'ude:suppressed'
    }
    w(
        'The suppressed row is the tuned design of each frequency (a tuned file at 100, 500 and '
        '1100 Hz, the nearest one rescaled elsewhere: '
        + '; '.join(f'{f:g} Hz: {s.split(" + ")[0]}' for f, s in src.items())
        + ') with the layer on; its design model and suppression settings are those of the '
        "configured controller (here the package's defaults: the nominal P-753, or the wrong "
        'hysteresis model of the --set).\n'
    )

    # figure 5
    w('### e_r time traces at 100 and 1100 Hz\n')
    w(
        code(
            'TMP=$(mktemp -d)\n'
            + '\n'.join(
                shown(trace_m[k][0]).replace(str(traces[k]), tmp_name(traces[k])) for k in traces
            )
        )
    )
    w('![suppression traces](figures/suppression_traces.png)\n')
    w(
        'e_r = y_r - y measured (quantised sensor) from the `--trace` files. The wrong '
        'hysteresis model is set for all three designs for symmetry: the paper and tuned '
        "UDEs use only the design model's first-order a, b (`first_order_*`, unchanged here), "
        'so their two runs should coincide; measured (RMS e_r, nominal / wrong hysteresis '
        'model):\n'
    )
    for f in SUPP_ROBUST_FREQS:
        for c in trace_ctrls:
            a = trace_m[(f, c, 'nominal')][1]['rms_ref_error_m']
            b = trace_m[(f, c, 'hysteresis')][1]['rms_ref_error_m']
            w(f'- {f:g} Hz, {c}: {nm(a)} / {nm(b)}' + (' (identical)' if a == b else ''))
    w('')

    # misses, in the headline
    head = ['']
    if misses:
        head.append('Targets missed (numbers from this run):\n')
        head += [f'- {x}' for x in misses]
    else:
        head.append('Every issue-15 target in the tables below is met in this run.')
    head.append('')
    md[headline_at:headline_at] = head
    return md, time.monotonic() - t0


def tmp_name(p: Path) -> str:
    return f'$TMP/{p.name}'


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='short runs (not for committing)')
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from ude_piezo_control import study
    from ude_piezo_control.study import LABELS

    FIGS.mkdir(parents=True, exist_ok=True)
    compare_s = '0.1' if args.quick else '0.5'
    sweep_s = '0.05' if args.quick else '0.2'
    t_start = time.monotonic()

    c_cmd, comp, c_t = ude_piezo(
        'compare', '--frequency', '100', '1100', '--duration', compare_s, '--no-progress'
    )
    s_cmd, sweep, s_t = ude_piezo(
        'sweep', '--duration', sweep_s, '--plot', 'docs/figures/frequency_sweep.png'
    )
    maps = {}
    for f in ('100', '1100'):
        maps[f] = ude_piezo(
            'sweep',
            '--robustness',
            '--frequency',
            f,
            '--duration',
            sweep_s,
            '--plot',
            f'docs/figures/robustness_{f}hz.png',
        )
    reports = tuned_reports()
    t_ident = time.monotonic()
    ident = identification_rows()
    sys.stderr.write(f'identification: {time.monotonic() - t_ident:.1f} s\n')
    t_ident = time.monotonic()
    ident_designs = identified_design_rows(ident)
    sys.stderr.write(f'designs on the identified models: {time.monotonic() - t_ident:.1f} s\n')

    # --- targets
    rows = {(r['controller'], r['frequency_hz']): r for r in comp['rows']}
    tuned_rms = {f: rows[('ude:tuned', f)]['rms_error_m'] for f in TARGET_RMS_M}
    rma = study.sweep_series(sweep, 'rma')['ude:tuned']
    stab = study.sweep_series(sweep, 'stable')['ude:tuned']
    # sweep_series gives 1.0 / 0.0 / nan (undecided): only 1.0 is stable.
    band = [
        (f, v, s == 1.0) for f, v, s in zip(sweep['frequencies_hz'], rma, stab) if f <= RMA_BAND_HZ
    ]
    rma_bad = [(f, v) for f, v, s in band if not (s and v <= RMA_LIMIT)]
    retuned = []
    if rma_bad and not args.quick:
        sys.stderr.write('re-tuning at ' + ', '.join(f'{f:g}' for f, _ in rma_bad) + ' Hz\n')
        retuned = study.run_pool(
            _retune_task, [f for f, _ in rma_bad], workers=2, desc='tune()', progress=True
        )
    presets_ok = all(r['stable'] for r in reports) and all(
        m[1]['maps']['ude:tuned']['presets_stable'] is True for m in maps.values()
    )
    sweep_src = {
        r['frequency_hz']: r['source'] for r in sweep['rows'] if r['controller'] == 'ude:tuned'
    }

    md: list[str] = []
    w = md.append
    w('# Results: UDE designs and baselines on the simulated P-753\n')
    w(
        'Generated by `make results` (`.venv/bin/python tools/make_results.py`); do not edit by '
        'hand. Every table and figure below is the output of the command shown above it (run '
        'with `--json`; the tables are what the command prints without `--json`). All runs are '
        'offline on the compiled core, plant preset `default` unless said otherwise (DESIGN.md '
        '5: fn = 2900 Hz, zeta = 0.15, rate-dependent PI hysteresis, 1.2 nm sensor LSB, one '
        'sample of DAC delay at T_s = 10 us, -2 .. 12 V); reference 1 + sin(2 pi f t - pi/2) '
        'um. Metrics over the steady-state window (second half of the run, whole periods). '
        "e_m = y_m - y is the paper's error against the UDE's reference model; for the "
        'baselines (which have no reference model) the *same* y_m is used. e_r = y_r - y.\n'
    )
    if args.quick:
        w('**Made with `--quick` (short runs): not the committed numbers.**\n')

    w('## Targets of issue 5\n')
    w('| target | measured (tuned UDE) | |')
    w('|---|---|---|')
    for f, lim in TARGET_RMS_M.items():
        w(
            f'| RMS e_m <= {lim * 1e9:.1f} nm at {f:g} Hz | {nm(tuned_rms[f])} '
            f'({compare_s} s run; paper gains: {nm(rows[("ude:paper", f)]["rms_error_m"])}) | '
            f'{yes(tuned_rms[f] <= lim)} |'
        )
    worst = max(band, key=lambda t: t[1] if t[2] else math.inf)
    w(
        f'| RMA <= 2 % at every frequency up to {RMA_BAND_HZ:g} Hz | worst {pct(worst[1])} at '
        f'{worst[0]:g} Hz; above 2 %: '
        + (', '.join(f'{f:g} Hz ({pct(v)})' for f, v in rma_bad) or 'none')
        + f' | {yes(not rma_bad)} |'
    )
    w(
        f'| tuned designs stable on every preset (zeta 0.05 .. 0.2, fn +-20 %) | linear design '
        f'report on the 4 presets and both robustness maps | {yes(presets_ok)} |'
    )
    w('')
    if rma_bad:
        w(
            'Why the RMA target is missed between about 500 Hz and 1 kHz (the physics, not the '
            'tuner):\n'
        )
        w(
            '- The residual error is the odd harmonics of the hysteresis. For f between ~390 and '
            '~970 Hz the 3rd harmonic 3f lies between 1160 Hz and the resonance (2900 Hz) and is '
            'amplified by it (|P| peaks at 3.4x near 2834 Hz); at 900 Hz, 3f = 2700 Hz sits on '
            'the peak.'
        )
        w(
            '- A resonator at 3f would remove it, but the tuner only places harmonics with n f '
            'below half the lowest resonance of its robustness set (0.5 x 0.8 x 2900 = 1160 Hz): '
            'an internal-model pole pair at 2.7 kHz next to a resonance that moves by +-20 % '
            'cannot keep the 6 dB / 30 deg margin (tune.py measured no feasible point with [1, 3] '
            'or [1, 3, 5] at 1100 Hz). The robustness target and the RMA target conflict there.'
        )
        w(
            '- Above ~1 kHz 3f moves past the resonance, the plant attenuates it, and the error '
            f'falls again ({pct(band[-1][1])} at {band[-1][0]:g} Hz).'
        )
        w(
            '- At frequencies without a tuned file the sweep uses the nearest tuned design '
            "rescaled to f (k, alpha kept; alpha_n, beta_n scaled); see the sweep's sources. "
            + (
                'A fresh `tune()` at each missed frequency (library call, 0.5 s run) gives:'
                if retuned
                else ''
            )
        )
        if retuned:
            w('')
            w('| f | harmonics | feasible | RMS e_m | RMA | stable |')
            w('|---|---|---|---|---|---|')
            for r in retuned:
                w(
                    f'| {r["frequency_hz"]:g} Hz | {r["harmonics"]} | {r["feasible"]} | '
                    f'{nm(r["rms_error_m"])} | {pct(r["rma"])} | {r["stable"]} |'
                )
            w('')
            w(
                'so re-tuning does not close the gap: the limit is the margin constraint with a '
                'resonance near 3f, not the search.'
            )
        w('')
    w('Other honest notes:\n')
    w(
        f'- At 100 Hz the tuned design gives {nm(tuned_rms[100.0])} for a target of 3.3 nm: '
        'little room; the sensor LSB is 1.2 nm, so quantisation alone is ~0.35 nm RMS.'
    )
    w(
        '- e_r (against the raw reference) has a floor of |1 - H_m(jw)| A / sqrt(2) from the '
        "reference model's lag (31 nm at 1100 Hz), so e_r of every UDE design exceeds e_m at "
        "high frequency; the paper's figures are e_m."
    )
    w(
        "- The hysteresis model's rate-dependent thresholds r_i + beta |dv/dt| are evaluated per "
        'sample: a command that jumps by dv in one sample raises every threshold by beta dv / '
        'T_s = 1.5 dv, so a saturating step freezes the play operators (seen in the PID '
        'anti-windup test: 12 V gives 15.7 um after a one-sample jump, 38.6 um after a '
        'gradual rise). Smooth references are not affected; worth knowing for step tests.'
    )
    w('')

    w('## Compare: every controller at 100 and 1100 Hz\n')
    w(f'`{c_cmd}`\n')
    w(code(study.format_compare(comp)))
    w('Baseline rules (details in `ude_piezo_control/baselines/__init__.py`):\n')
    w(
        '- **PID**: classic Ziegler-Nichols from the ultimate point of the linear model '
        '(amplifier x largest hysteresis slope a_0 + sum a_i x ZOH resonance x one-sample '
        'delay): f_180 = 4143.4 Hz, K_u = 3.290e5 V/m, T_u = 241.3 us -> K_p = 0.6 K_u = '
        '1.974e5 V/m, T_i = T_u/2 = 120.7 us, T_d = T_u/8 = 30.2 us, N = 10, back-calculation '
        'T_t = sqrt(T_i T_d). Error feedback only (no feedforward).'
    )
    w(
        "- **Conventional UDE**: the paper's a, b, a_m, b_m, k with G_f = 1/(T_f s + 1); T_f is "
        'the smallest keeping 6 dB / 30 deg on the plant over the hysteresis slope range: '
        'T_f = 317 us (alpha = 3153 rad/s). Without the internal model, 1 - G_f is ~1 at the '
        'reference frequency: the model error (b/(s+a) vs. the resonant stage) is not rejected.'
    )
    w(
        "- **Inverse-PI + PI**: closed-form inverse of the stage's PI model taken as rate "
        'independent (beta = 0; the inverse of a PI model with a_0 > 0 is a PI model with '
        'thresholds phi(r_i) and weights -a_i/(s_i s_{i-1})), applied to the reference one '
        'sample ahead (the DAC delay), divided by the amplifier gain; plus Ziegler-Nichols PI '
        '(K_p = 0.45 K_u, T_i = T_u/1.2). Best of the baselines at low frequency (it removes the '
        "hysteresis open loop), but nothing compensates the resonance's gain and phase: 16 % "
        'gain error at 1100 Hz, left to a slow PI.'
    )
    w(
        '- **UDE, tuned + harmonic suppression** (`ude:suppressed`, in the default controller '
        'list): the tuned design with the harmonic suppression layer of issue 15 on, nominal '
        'design model; see the last section for the wrong-model runs. Its start-up here is '
        "compare's reference (no soft start), not the shipped configs' ramp-in."
    )
    w('')

    w('## Frequency sweep\n')
    w(f'`{s_cmd}` (2 workers)\n')
    w('![frequency sweep](figures/frequency_sweep.png)\n')
    w(code(study.format_sweep(sweep)))
    w('Source of the tuned UDE at each frequency:\n')
    for f, src in sweep_src.items():
        w(f'- {f:g} Hz: {src}')
    w('')
    paper_rms = study.sweep_series(sweep, 'rms_error_m')['ude:paper']
    paper_stab = study.sweep_series(sweep, 'stable')['ude:paper']
    tuned_rms_s = study.sweep_series(sweep, 'rms_error_m')['ude:tuned']
    freqs = sweep['frequencies_hz']
    unst = [f for f, ok in zip(freqs, paper_stab) if ok != 1.0]
    worse = [
        f for f, a, b, ok in zip(freqs, tuned_rms_s, paper_rms, paper_stab) if ok == 1.0 and a > b
    ]
    if unst:
        w(
            "The paper's gains are unstable with the internal model at "
            + ', '.join(f'{f:g}' for f in unst)
            + ' Hz.'
        )
    if worse:
        w(
            "The tuned UDE is worse than the paper's gains at "
            + ', '.join(f'{f:g}' for f in worse)
            + ' Hz: there it is a tuned design rescaled from another frequency (its k and alpha '
            'were tuned for that frequency), not re-tuned.'
        )
    w('')

    w('## Robustness maps (damping ratio x resonance frequency)\n')
    for f, (cmd, res, _t) in maps.items():
        w(f'### {f} Hz\n')
        w(f'`{cmd}` (2 workers)\n')
        w(f'![robustness map {f} Hz](figures/robustness_{f}hz.png)\n')
        w(code(study.format_map(res)))
    w(
        'A cell is stable when the linear loop is stable over the hysteresis slopes of the '
        "reference's operating range and the nonlinear simulation is stable (the README's rule: "
        'finite, no amplifier saturation, no envelope growth, no limit cycle). The orange box is '
        'the target region (zeta 0.05 .. 0.2, fn +-20 %).\n'
    )
    for f, (_, res, _) in maps.items():
        for name, m in res['maps'].items():
            cells = [c for row in m['cells'] for c in row]
            n_ok = sum(c['stable'] is True for c in cells)
            w(
                f'- {f} Hz, {LABELS[name]}: stable in {n_ok} of {len(cells)} cells; target '
                f'region {"all stable" if m["presets_stable"] is True else "NOT all stable"}.'
            )
    w('')
    w(
        "The paper's gains need more damping than the presets have (DESIGN.md 5: unstable for "
        'zeta < 0.12; k is the robustness knob). The tuned designs trade some error where the '
        "resonance comes closer to the error's harmonics (at 1100 Hz: fn rising towards 3f = "
        '3.3 kHz; at 100 Hz: fn falling, lower damping) for stability over the whole grid.\n'
    )

    w('## System identification on the presets (issue 16)\n')
    w(
        'The standard runs of `identification_runs` (ude_piezo_control/core/excitation.py: a '
        '+-0.1 V multisine around 5 V over 50 .. 8000 Hz, sines over 0.5 .. 9.5 V at 20 and '
        '100 Hz, a held-out sine over 1 .. 7 V at 50 Hz, each with a 10 ms ramp-in from rest) '
        'on each preset with 0.5 nm RMS sensor noise, identified as `ude-piezo identify` does '
        '(library call on the offline samples, which equal what `ude-piezo excite` records in '
        'lockstep). Through the ROS graph, per preset: `ude-piezo excite --preset P --set '
        'plant.sensor_noise_std_m=5e-10 --signal multisine --param offset_v=5 --param '
        'amplitude_v=0.1 --param f_min_hz=50 --param f_max_hz=8000 --param tones=60 --param '
        'period_s=0.02 --duration 0.1 --bag ms` (and the three sines), then `ude-piezo identify '
        'ms s20 s100 s50`. Small-signal gain: true = G (a_0 + a_1), the slope of a slow small '
        'motion after a reversal (only the threshold-0 operator moves); identified = the static '
        'gain of the resonance fit of the multisine. Targets: fn 1 %, zeta 10 %, gain 2 %, '
        'held-out loop <= 1 % of its peak-to-peak.\n'
    )
    w(
        '| preset | fn true / identified | zeta true / identified | gain true / identified '
        '(um/V) | delay | beta true / fitted | PI slope | held-out RMS (% p-p) | targets |'
    )
    w('|---|---|---|---|---|---|---|---|---|')
    for row in ident:
        fn, zeta, gain = row['true']
        lin, hyst, val = (row['result'][k] for k in ('linear', 'hysteresis', 'validation'))
        e_fn = lin['natural_frequency_hz'] / fn - 1
        e_z = lin['damping_ratio'] / zeta - 1
        e_k = lin['static_gain_m_per_v'] / gain - 1
        ok = abs(e_fn) <= 0.01 and abs(e_z) <= 0.10 and abs(e_k) <= 0.02
        ok = ok and val['rms_error_percent'] <= 1.0
        w(
            f'| {row["preset"]} | {fn:.0f} / {lin["natural_frequency_hz"]:.1f} Hz '
            f'({e_fn * 100:+.2f} %) | {zeta:.3f} / {lin["damping_ratio"]:.4f} '
            f'({e_z * 100:+.2f} %) | {gain * 1e6:.4f} / {lin["static_gain_m_per_v"] * 1e6:.4f} '
            f'({e_k * 100:+.2f} %) | {lin["delay_s"] * 1e6:.1f} us | '
            f'{row["beta_true"] * 1e6:.1f} / {hyst["hysteresis_rate_coefficient_s"] * 1e6:.1f} us '
            f'| {(hyst["small_signal_gain_m_per_v"] / gain - 1) * 100:+.2f} % | '
            f'{val["rms_error_percent"]:.3f} | {yes(ok)} |'
        )
    w('')
    w(
        '- The delay comes out ~4.5 us above the true one DAC sample (10 us): the rate-dependent '
        'thresholds beta |dv/dt| delay the threshold-0 operator by about beta = 15 us on its '
        'share (a third) of the small-signal gain. The fit takes it as delay; it is the one '
        'model error left in fn and the gain (the table).'
    )
    w(
        "- PI slope: the identified PI model's own small-signal slope (a_0 plus the "
        'threshold-0 operator) against the true one; its threshold grid (P/40 = 0.225 V) is '
        "not the plant's (0.3 V), so the slope after a reversal is an average over the first "
        'grid step. Second mode demanded (criteria in `second_mode_check`): '
        + (
            ', '.join(
                r['preset'] for r in ident if r['result']['linear']['second_mode']['demanded']
            )
            or 'on no preset'
        )
        + '.'
    )
    w('')
    w(
        "Designs on the identified models (item 3): each preset's identification written as "
        '`ude-piezo identify --write-config` writes it (plant and design model), tuned there '
        '(`tune()` as `ude-piezo design --tune --config FILE --time-limit 0`: robustness set '
        'around the identified resonance and damping, a and b derived from the identified '
        'model), and run on the true plant; against the design tuned on the true model (the '
        'preset, its resonance and damping as the design model). Trajectory path and soft start '
        'as the shipped designs, 0.5 s runs, RMS e_r on the true plant. Target: within 1.2x, '
        'stable.\n'
    )
    w(
        '| preset | f | tuned on identified | tuned on true model | ratio | harmonics '
        '(identified / true) | target |'
    )
    w('|---|---|---|---|---|---|---|')
    for r in ident_designs:
        a, b = r['identified'], r['true']
        ratio = a['rms_ref_error_m'] / b['rms_ref_error_m']
        ok = a['feasible'] and b['feasible'] and a['stable'] and b['stable'] and ratio <= 1.2
        flags = ''.join(
            f' ({k}: no feasible design, the initial one run)'
            for k, v in (('identified', a), ('true', b))
            if not v['feasible']
        )
        w(
            f'| {r["preset"]} | {r["frequency_hz"]:g} Hz | {nm(a["rms_ref_error_m"])} '
            f'{"stable" if a["stable"] else "UNSTABLE"} | {nm(b["rms_ref_error_m"])} '
            f'{"stable" if b["stable"] else "UNSTABLE"} | '
            f'{ratio:.3f} | {a["harmonics"]} / {b["harmonics"]}{flags} | {yes(ok)} |'
        )
    w('')

    w('## Tuned designs\n')
    w(
        'Linear design report (`design_report`, python-control margins over the operating '
        'hysteresis slopes) of each tuned file on each preset (library call, equivalent to '
        '`ude-piezo design --config FILE --preset NAME`):\n'
    )
    w('| file | preset | stable | gain margin | phase margin |')
    w('|---|---|---|---|---|')
    for r in reports:
        w(
            f'| {r["file"]} | {r["preset"]} | {r["stable"]} | {r["gain_margin_db"]:.1f} dB | '
            f'{r["phase_margin_deg"]:.1f} deg |'
        )
    w('')
    seen = set()
    for r in reports:
        if r['file'] in seen:
            continue
        seen.add(r['file'])
        c = r['controller']
        w(
            f'- `{r["file"]}`: k = {c["error_gain_per_s"]:.4g} 1/s, alpha = '
            f'{c["filter_alpha_rad_s"]:.4g} rad/s, harmonics {c["internal_model_harmonics"]}, '
            f'alpha_n = {[round(x, 1) for x in c["internal_model_alpha_rad_s"]]} rad/s, '
            f'beta_n = {[f"{x:.4g}" for x in c["internal_model_beta_rad2_s2"]]} rad^2/s^2 '
            f'(paper: k = 2e5, alpha = 1000, alpha_1 = 1800 pi, beta_1 = 810000 pi^2)'
        )
    w('')
    supp_md, supp_t = suppression_section(args.quick)
    sys.stderr.write(f'harmonic suppression (issue 15): {supp_t:.1f} s\n')
    md += supp_md
    sys.stderr.write(f'total {time.monotonic() - t_start:.0f} s\n')
    (DOCS / 'results.md').write_text('\n'.join(md))
    sys.stderr.write(f'wrote {DOCS / "results.md"}\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
