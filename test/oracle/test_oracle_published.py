"""The deterministic numbers README.md and docs/results.md publish, reproduced.

Every number is parsed from the documents themselves (so an edit that misstates one fails, and
so does a code change that moves one) and recomputed: simulation metrics by running the command
the document names (in this process, with ``--json``), theory numbers with python-control or
by hand. Not checked: timings and benchmark rates, the outputs of time-limited searches (the
re-tuning table of results.md), and claims without a number.

Agreement "at 3 significant digits": |computed - published| <= half a unit in the third
significant digit of the published value, or half a unit of its last digit shown when it shows
fewer (a published 30.9 accepts 30.85 .. 30.95, a published 10.03 accepts 9.98 .. 10.08).

README rows are found by their command column (`ude-piezo simulate ...`), whatever the other
columns say; a row whose command cannot be run here (``...``, benchmarks) is not checked.
"""

import contextlib
import dataclasses
import functools
import io
import json
import math
import re
import shlex

import numpy as np
import pytest
from oracle_helpers import FREQS_HZ, REPO, nominal_responses, paper_loop_of

README = REPO / 'README.md'
RESULTS = REPO / 'docs' / 'results.md'
NUMBER = r'[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?'


# -- the rule ------------------------------------------------------------------------------------


def tolerance(published):
    """Half a unit of the 3rd significant digit (or of the last digit shown, if coarser)."""
    text = published.lower()
    mantissa, _, exponent = text.partition('e')
    decimals = len(mantissa.split('.')[1]) if '.' in mantissa else 0
    shown = 10.0 ** (int(exponent or 0) - decimals)
    p = float(published)
    sig3 = 10.0 ** (math.floor(math.log10(abs(p))) - 2) if p != 0.0 else 0.0
    return 0.5 * max(sig3, shown)


def agrees(published, value):
    return (
        value is not None
        and math.isfinite(value)
        and abs(value - float(published)) <= tolerance(published) * (1 + 1e-9)
    )


def assert_agrees(published, value, what):
    assert agrees(published, value), f'{what}: published {published}, computed {value!r}'


def test_tolerance_rule():
    assert tolerance('10.03') == pytest.approx(0.05)
    assert tolerance('30.9') == pytest.approx(0.05)
    assert tolerance('0.19') == pytest.approx(0.005)
    assert tolerance('3.290e5') == pytest.approx(500.0)
    assert tolerance('2043.19') == pytest.approx(5.0)
    assert agrees('2.54', 2.5449) and not agrees('2.54', 2.546)


# -- running the commands ------------------------------------------------------------------------


@functools.cache
def cli_json(args):
    """``ude-piezo ARGS --json`` in this process; the parsed JSON."""
    from ude_piezo_control.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(list(args) + ['--json'])
    assert code == 0, f'ude-piezo {" ".join(args)} exited with {code}'
    return json.loads(out.getvalue())


def normalised(command):
    """The arguments of a documented command, as run here (no figure written, no bars)."""
    args = shlex.split(command)
    assert args[0] == 'ude-piezo', command
    args = args[1:]
    if '--plot' in args:
        i = args.index('--plot')
        del args[i : i + 2]
    if args[0] in ('compare', 'sweep') and '--no-progress' not in args:
        args.append('--no-progress')
    return tuple(args)


# -- README: the measured table ------------------------------------------------------------------


def table_cells(line):
    """Cells of a markdown table row; a | inside backticks does not split."""
    cells, cur, code = [], '', False
    for ch in line.strip().strip('|'):
        if ch == '`':
            code = not code
        if ch == '|' and not code:
            cells.append(cur.strip())
            cur = ''
        else:
            cur += ch
    cells.append(cur.strip())
    return cells


def readme_simulate_rows():
    rows = []
    for line in README.read_text(encoding='utf-8').splitlines():
        if not line.startswith('|'):
            continue
        cells = table_cells(line)
        for i, cell in enumerate(cells):
            m = re.fullmatch(r'`(ude-piezo simulate[^`]*)`', cell)
            if m and '...' not in m.group(1) and i + 1 < len(cells):
                rows.append((cells[0], m.group(1), cells[i + 1]))
    return rows


README_ROWS = readme_simulate_rows()


def test_readme_has_simulate_rows():
    assert len(README_ROWS) >= 3, 'the README measured table lost its simulate rows'


@pytest.mark.parametrize('what, command, result', README_ROWS, ids=[c for _, c, _ in README_ROWS])
def test_readme_simulate_row(what, command, result):
    from ude_piezo_control.core.plant import PRESETS

    claims = re.sub(r'\([^)]*\)', '', result)  # "(paper's experiment: 3.3 nm)" is not ours
    fields = {
        'rms_error_m': re.search(rf'RMS e ({NUMBER}) nm', claims),
        'max_abs_error_m': re.search(rf'max ({NUMBER}) nm', claims),
        'rma': re.search(rf'RMA ({NUMBER}) %', claims),
        'rms_ref_error_m': re.search(rf'RMS e_r ({NUMBER}) nm', claims),
        'startup_max_abs_ref_error_m': re.search(rf'start-up ({NUMBER}) nm', claims),
        'settling_time_s': re.search(rf'settles in ({NUMBER}) ms', claims),
    }
    scale = {
        'rms_error_m': 1e9,
        'max_abs_error_m': 1e9,
        'rma': 100.0,
        'rms_ref_error_m': 1e9,
        'startup_max_abs_ref_error_m': 1e9,
        'settling_time_s': 1e3,
    }
    stable = (
        False
        if re.search(r'\bunstable\b', claims)
        else True
        if re.search(r'\bstable\b', claims)
        else None
    )
    assert any(fields.values()) or stable is not None, f'nothing to check in {result!r}'
    args = list(normalised(command))
    runs = [tuple(args)]
    # Presets the row names besides the command's own ("`low-damping` / `fn-low`").
    named = [p for p in re.findall(r'`([\w-]+)`', what) if p in PRESETS]
    if '--preset' in args:
        i = args.index('--preset')
        runs += [tuple(args[: i + 1] + [p] + args[i + 2 :]) for p in named if p != args[i + 1]]
    for run in runs:
        m = cli_json(run)
        for key, found in fields.items():
            if found:
                assert_agrees(found.group(1), m[key] * scale[key], f'{" ".join(run)}: {key}')
        if stable is not None:
            assert m['stable'] is stable, f'{" ".join(run)}: stable is {m["stable"]}'


# -- README: theory numbers ----------------------------------------------------------------------


def test_readme_reference_model_floor():
    """|1 - H_m(jw)| A / sqrt(2) at the stated frequency, with python-control's H_m."""
    from ude_piezo_control.core.ude import ControllerParameters

    text = README.read_text(encoding='utf-8')
    m = re.search(rf'= ({NUMBER}) nm RMS at ({NUMBER}) Hz for A = ({NUMBER}) µm', text)
    assert m, 'README no longer states the e_r floor of the reference model'
    p = ControllerParameters()
    hm = paper_loop_of(p).hm
    w = 2 * math.pi * float(m.group(2))
    floor = abs(1 - complex(hm(1j * w))) * float(m.group(3)) * 1e-6 / math.sqrt(2)
    assert_agrees(m.group(1), floor * 1e9, 'e_r floor')


def test_readme_closed_loop_figures():
    """The README's figures for y/y_r and y/u_d on the nominal plant, measured from time series.

    "y/y_r within X dB of b_m/(s + a_m) (eq. 22), y/u_d within Y dB / Z deg of (1 - G_f)/(s + k)"
    (no delay, the setting of the theorems) and "with the one-sample delay the nominal loop
    departs from eq. (23) by up to U dB / V deg": bounds, and the "up to" a maximum, over the
    paper's gains at 100 and 1100 Hz and 13 frequencies from 10 Hz to 2 kHz.
    """
    text = README.read_text(encoding='utf-8')
    within = re.search(
        rf'y/y_r within ({NUMBER}) dB of b_m.*?y/u_d within ({NUMBER}) dB / '
        rf'({NUMBER})° of',
        text,
        re.DOTALL,
    )
    upto = re.search(rf'departs from eq\. \(23\) by up to ({NUMBER}) dB / ({NUMBER})°', text)
    assert within or upto, 'README no longer states the eq. (22)/(23) figures'

    def worst(delay):
        g_r = g_d = ph_d = 0.0
        for f_im in (100.0, 1100.0):
            loop = paper_loop_of_cached(f_im)
            for fr in FREQS_HZ:
                if fr == f_im:
                    continue
                y_r, y_d = nominal_responses(f_im, 1e-5, delay, fr)
                s = 2j * math.pi * fr
                rr, rd = y_r / complex(loop.hm(s)), y_d / complex(loop.hd(s))
                g_r = max(g_r, abs(20 * math.log10(abs(rr))))
                g_d = max(g_d, abs(20 * math.log10(abs(rd))))
                ph_d = max(ph_d, abs(math.degrees(np.angle(rd))))
        return g_r, g_d, ph_d

    if within:
        g_r, g_d, ph_d = worst(0)
        assert (
            g_r < float(within.group(1))
            and g_d < float(within.group(2))
            and ph_d < float(within.group(3))
        ), (g_r, g_d, ph_d)
    if upto:
        _, g_d, ph_d = worst(1)
        assert_agrees(upto.group(1), g_d, 'largest |y/u_d| deviation with the delay, dB')
        assert_agrees(upto.group(2), ph_d, 'largest y/u_d phase deviation with the delay, deg')


@functools.cache
def paper_loop_of_cached(f_im):
    from ude_piezo_control.core.ude import ControllerParameters

    return paper_loop_of(ControllerParameters(internal_model_frequency_hz=f_im))


# -- docs/results.md: every command's output -----------------------------------------------------


def result_blocks():
    """(command, the fenced block after it) for every `ude-piezo ...` line of results.md."""
    lines = RESULTS.read_text(encoding='utf-8').splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = re.match(r'^`(ude-piezo [^`]+)`', lines[i])
        if m:
            j = i + 1
            while j < len(lines) and not lines[j].startswith('```'):
                j += 1
            k = j + 1
            while k < len(lines) and not lines[k].startswith('```'):
                k += 1
            out.append((m.group(1), '\n'.join(lines[j + 1 : k])))
            i = k
        i += 1
    return out


BLOCKS = result_blocks()
#: What a comparison looks at: numbers (with the sweep's * for unstable and ? for undecided)
#: and verdict words.
TOKEN = re.compile(rf'{NUMBER}[*?]?|\bUNST\b|\byes\b|\bNO\b')


def formatted(args, result):
    from ude_piezo_control import study

    if args[0] == 'compare':
        return study.format_compare(result)
    if '--robustness' in args:
        return study.format_map(result)
    return study.format_sweep(result)


def test_results_has_its_commands():
    kinds = [shlex.split(c)[1] for c, _ in BLOCKS]
    assert kinds.count('compare') >= 1 and kinds.count('sweep') >= 3, kinds


@pytest.mark.parametrize('command, block', BLOCKS, ids=[c for c, _ in BLOCKS])
def test_results_block_reproduced(command, block):
    """The block printed under a command is that command's output, number by number."""
    args = normalised(command)
    text = formatted(args, cli_json(args))
    want, got = TOKEN.findall(block), TOKEN.findall(text)
    assert len(want) == len(got), f'{command}: {len(want)} published values, {len(got)} now'
    bad = []
    for w, g in zip(want, got, strict=True):
        if re.fullmatch(rf'{NUMBER}[*?]?', w) and re.fullmatch(rf'{NUMBER}[*?]?', g):
            mark_w, mark_g = w.lstrip('+-.0123456789eE'), g.lstrip('+-.0123456789eE')
            if mark_w != mark_g or not agrees(w.rstrip('*?'), float(g.rstrip('*?'))):
                bad.append((w, g))
        elif w != g:
            bad.append((w, g))
    assert not bad, f'{command}: published vs now: {bad[:12]}'


# -- docs/results.md: tables and sentences made from those runs ----------------------------------


def run_of(kind, robust_f=None):
    for command, _ in BLOCKS:
        args = normalised(command)
        if args[0] != kind or (robust_f is None) != ('--robustness' not in args):
            continue
        if robust_f is None or float(args[args.index('--frequency') + 1]) == robust_f:
            return cli_json(args)
    raise AssertionError(f'results.md has no {kind} {robust_f or ""} command')


def test_results_targets_table():
    text = RESULTS.read_text(encoding='utf-8')
    comp = {(r['controller'], r['frequency_hz']): r for r in run_of('compare')['rows']}
    found = re.findall(
        rf'\| RMS e_m <= ({NUMBER}) nm at ({NUMBER}) Hz \| ({NUMBER}) nm '
        rf'\([^;]*; paper gains: ({NUMBER}) nm\) \| \*\*(met|missed)\*\* \|',
        text,
    )
    assert found, 'results.md lost its RMS targets'
    for limit, f, tuned, paper, verdict in found:
        f = float(f)
        got_t = comp[('ude:tuned', f)]['rms_error_m'] * 1e9
        assert_agrees(tuned, got_t, f'tuned UDE at {f:g} Hz')
        assert_agrees(paper, comp[('ude:paper', f)]['rms_error_m'] * 1e9, f'paper at {f:g} Hz')
        assert (verdict == 'met') == (got_t <= float(limit))
    m = re.search(
        rf'\| RMA <= ({NUMBER}) % at every frequency up to ({NUMBER}) Hz \| worst '
        rf'({NUMBER}) % at ({NUMBER}) Hz; above [^:]*: ([^|]*)\|',
        text,
    )
    assert m, 'results.md lost its RMA target'
    limit, band = float(m.group(1)) / 100, float(m.group(2))
    rows = [
        r
        for r in run_of('sweep')['rows']
        if r['controller'] == 'ude:tuned' and r['frequency_hz'] <= band
    ]
    worst = max(rows, key=lambda r: r['rma'] if r['stable'] else math.inf)  # as make_results
    assert_agrees(m.group(3), worst['rma'] * 100, 'worst RMA')
    assert float(m.group(4)) == worst['frequency_hz']
    listed = re.findall(rf'({NUMBER}) Hz \(({NUMBER}) %\)', m.group(5))
    over = [r for r in rows if not (r['stable'] and r['rma'] <= limit)]
    assert [float(f) for f, _ in listed] == [r['frequency_hz'] for r in over]
    for (_, v), r in zip(listed, over, strict=True):
        assert_agrees(v, r['rma'] * 100, f'RMA at {r["frequency_hz"]:g} Hz')
    falls = re.search(rf'falls again \(({NUMBER}) % at ({NUMBER}) Hz\)', text)
    if falls:
        last = next(r for r in rows if r['frequency_hz'] == float(falls.group(2)))
        assert_agrees(falls.group(1), last['rma'] * 100, 'RMA at the end of the band')


def test_results_sweep_sentences():
    text = RESULTS.read_text(encoding='utf-8')
    rows = run_of('sweep')['rows']
    paper = {r['frequency_hz']: r for r in rows if r['controller'] == 'ude:paper'}
    tuned = {r['frequency_hz']: r for r in rows if r['controller'] == 'ude:tuned'}
    unst = re.search(
        r"The paper's gains are unstable with the internal model at ([\d., ]+) Hz", text
    )
    if unst:
        listed = [float(x) for x in re.findall(NUMBER, unst.group(1))]
        assert listed == [f for f, r in paper.items() if not r['stable']]
    worse = re.search(r"The tuned UDE is worse than the paper's gains at ([\d., ]+) Hz", text)
    if worse:
        listed = [float(x) for x in re.findall(NUMBER, worse.group(1))]
        assert listed == [
            f
            for f in paper
            if paper[f]['stable'] and tuned[f]['rms_error_m'] > paper[f]['rms_error_m']
        ]
    assert unst or worse, 'results.md lost its sweep sentences'


def test_results_robustness_counts():
    from ude_piezo_control.study import LABELS

    text = RESULTS.read_text(encoding='utf-8')
    found = re.findall(
        rf'- ({NUMBER}) Hz, (.+?): stable in (\d+) of (\d+) cells; target region '
        r'(all stable|NOT all stable)\.',
        text,
    )
    assert len(found) >= 4, 'results.md lost its robustness counts'
    names = {label: name for name, label in LABELS.items()}
    for f, label, n_ok, n_all, region in found:
        m = run_of('sweep', float(f))['maps'][names[label]]
        cells = [c for row in m['cells'] for c in row]
        # Undecided cells (stable None) are not stable.
        assert (int(n_ok), int(n_all)) == (sum(c['stable'] is True for c in cells), len(cells)), (
            f'{f} Hz, {label}'
        )
        assert (region == 'all stable') == (m['presets_stable'] is True)


def _design_report(task):
    from ude_piezo_control.config import build_config
    from ude_piezo_control.design.report import design_report

    path, preset = task
    base = build_config('default', [REPO / path])
    cfg = dataclasses.replace(build_config(preset, [REPO / path]), controller=base.controller)
    rep = design_report(cfg)
    return bool(rep['stable']), rep['gain_margin_db'], rep['phase_margin_deg']


def test_results_tuned_design_margins():
    """The linear design report (python-control margins) of each tuned file, default plant.

    A report takes ~5 s here, so only the rows of the default preset are recomputed (two
    reports, on the study's two worker processes); the other presets' rows are not checked.
    """
    from ude_piezo_control.study import run_pool

    text = RESULTS.read_text(encoding='utf-8')
    rows = re.findall(
        rf'\| (config/\S+\.yaml) \| ([\w-]+) \| (True|False) \| ({NUMBER}) dB \| '
        rf'({NUMBER}) deg \|',
        text,
    )
    rows = [r for r in rows if r[1] == 'default']
    assert len(rows) >= 2, 'results.md lost its tuned-design table'
    reports = run_pool(_design_report, [(r[0], r[1]) for r in rows], workers=2, progress=False)
    for (path, preset, stable, gm, pm), (ok, got_gm, got_pm) in zip(rows, reports, strict=True):
        where = f'{path} on {preset}'
        assert str(ok) == stable, where
        assert_agrees(gm, got_gm, f'{where}: gain margin')
        assert_agrees(pm, got_pm, f'{where}: phase margin')


def test_results_theory_numbers():
    """Numbers of results.md's prose, recomputed with python-control and by hand."""
    import control as ct

    from ude_piezo_control.core.plant import PlantParameters

    text = RESULTS.read_text(encoding='utf-8')
    pp = PlantParameters()
    wn = 2 * math.pi * pp.resonance_frequency_hz
    zeta = pp.damping_ratio
    stage = ct.tf([wn * wn], [1.0, 2 * zeta * wn, wn * wn])
    checked = 0
    # |P| peaks at 3.4x near 2834 Hz.
    m = re.search(rf'\|P\| peaks at ({NUMBER})x near ({NUMBER}) Hz', text)
    if m:
        f = np.linspace(2000.0, 3500.0, 15001)
        mag = np.abs(stage(2j * np.pi * f))
        assert_agrees(m.group(1), mag.max(), 'resonance peak')
        assert_agrees(m.group(2), f[np.argmax(mag)], 'frequency of the peak')
        checked += 1
    # 16 % gain error at 1100 Hz (the resonance's gain at the reference frequency).
    m = re.search(rf'({NUMBER}) % gain error at ({NUMBER}) Hz', text)
    if m:
        g = abs(stage(2j * math.pi * float(m.group(2))))
        assert_agrees(m.group(1), (g - 1) * 100, 'resonance gain error')
        checked += 1
    # Quantisation alone ~0.35 nm RMS: LSB / sqrt(12).
    m = re.search(rf'quantisation alone is ~({NUMBER}) nm RMS', text)
    if m:
        assert_agrees(m.group(1), pp.sensor_resolution_m / math.sqrt(12) * 1e9, 'LSB/sqrt 12')
        checked += 1
    # The Ziegler-Nichols ultimate point of the linear model: amplifier x largest slope
    # a_0 + sum a_i x ZOH stage x one sample of delay, from python-control's margins.
    m = re.search(
        rf'f_180 = ({NUMBER}) Hz, K_u = ({NUMBER}) V/m, T_u = ({NUMBER}) us -> '
        rf'K_p = 0.6 K_u = ({NUMBER}) V/m, T_i = T_u/2 = ({NUMBER}) us, '
        rf'T_d = T_u/8 = ({NUMBER}) us',
        text,
    )
    if m:
        ts = pp.sample_period_s
        slope = pp.hysteresis_linear_gain_m_per_v + sum(pp.hysteresis_weights_m_per_v)
        loop = (
            ct.c2d(stage, ts, 'zoh') * ct.tf([1.0], [1.0, 0.0], ts) * (pp.amplifier_gain * slope)
        )
        gm, _, _, w180, _, _ = ct.stability_margins(loop)
        f180 = w180 / (2 * math.pi)
        ku = gm  # 1 / |L| at the phase crossover, V/m
        for pub, val, what in (
            (m.group(1), f180, 'f_180'),
            (m.group(2), ku, 'K_u'),
            (m.group(3), 1e6 / f180, 'T_u'),
            (m.group(4), 0.6 * ku, 'K_p'),
            (m.group(5), 0.5e6 / f180, 'T_i'),
            (m.group(6), 0.125e6 / f180, 'T_d'),
        ):
            assert_agrees(pub, val, what)
        checked += 1
    m = re.search(rf'T_f = ({NUMBER}) us \(alpha = ({NUMBER}) rad/s\)', text)
    if m:
        assert_agrees(m.group(2), 1e6 / float(m.group(1)), 'alpha = 1 / T_f')
        checked += 1
    assert checked >= 3, 'results.md lost most of its theory numbers'
