#!/usr/bin/env python3
"""Peak memory of ``ude-piezo simulate`` and ``experiment`` against the run's duration.

Each run is a fresh process (``ude-piezo simulate --duration D --json``, 100 kHz, the default
plant and the paper's gains at 1100 Hz); its peak RSS is read from ``wait4``. Beside it, the
full-trace path a caller of ``simulate()`` takes (``metrics_of(cfg, simulate(...))``, every
signal held in memory) for the shorter durations, which grows with D. Then ``ude-piezo
experiment`` in lockstep, recording a bag, for ``--experiment`` durations (5 and 20 s: about
8 minutes). Targets: simulate 10000 s (1e9 samples) within 300 MB; a 20 s recorded experiment
within 300 MB and no larger than a 5 s one. Not part of ``make test``.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

FULL_TRACE = (
    'import sys\n'
    'from ude_piezo_control.config import build_config\n'
    'from ude_piezo_control.core.simulate import simulate\n'
    'from ude_piezo_control.analysis.runs import build_reference, metrics_of\n'
    "cfg = build_config('default', [], [], None)\n"
    'ref = build_reference(cfg)\n'
    'd = float(sys.argv[1])\n'
    'm = metrics_of(cfg, simulate(cfg.plant, cfg.controller, ref, d), ref)\n'
    "print(m['rms_error_m'])\n"
)


def child_peak(cmd):
    """(peak RSS MB, wall s, stdout): the child runs under a tiny wrapper that reports it."""
    wrapper = (
        'import os, subprocess, sys, time, json\n'
        't0 = time.perf_counter()\n'
        'p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, text=True)\n'
        'out = p.stdout.read()\n'
        '_, status, ru = os.wait4(p.pid, 0)\n'
        'print(json.dumps([ru.ru_maxrss / 1024.0, time.perf_counter() - t0, status, out]))\n'
    )
    r = subprocess.run(
        [sys.executable, '-c', wrapper, *cmd], capture_output=True, text=True, check=True
    )
    mb, wall, status, out = json.loads(r.stdout)
    if status != 0:
        raise SystemExit(f'{" ".join(cmd)} failed (status {status}): {r.stderr.strip()}')
    return mb, wall, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        '--durations',
        type=float,
        nargs='+',
        default=[1.0, 10.0, 100.0, 1000.0, 10000.0],
        help='simulated seconds of the streaming runs (default: 1 10 100 1000 10000)',
    )
    ap.add_argument(
        '--full-trace',
        type=float,
        nargs='*',
        default=[1.0, 10.0, 30.0],
        help='durations of the full-trace comparison runs (default: 1 10 30)',
    )
    ap.add_argument(
        '--experiment',
        type=float,
        nargs='*',
        default=[5.0, 20.0],
        help='durations of the recorded lockstep experiments (default: 5 20; none: skip)',
    )
    args = ap.parse_args()
    exe = os.path.join(os.path.dirname(sys.executable), 'ude-piezo')
    print('baseline: the same metrics from full traces, metrics_of(cfg, simulate(...)))')
    print(f'{"path":12s}{"duration s":>12s}{"samples":>14s}{"peak RSS MB":>14s}{"wall s":>10s}')
    for d in args.full_trace:
        mb, wall, _ = child_peak([sys.executable, '-c', FULL_TRACE, repr(d)])
        print(f'{"full traces":12s}{d:12g}{d * 1e5:14.3g}{mb:14.1f}{wall:10.1f}')
    rows = []
    for d in args.durations:
        mb, wall, out = child_peak([exe, 'simulate', '--duration', repr(d), '--json'])
        m = json.loads(out)
        rows.append((d, mb, wall))
        name = 'streaming'
        print(
            f'{name:12s}{d:12g}{m["steps"]:14.3g}{mb:14.1f}{wall:10.1f}'
            f'   RMS e {m["rms_error_m"] * 1e9:.2f} nm, stable {m["stable"]}'
        )
    d, mb, wall = rows[-1]
    print(
        f'largest run: {d:g} s in {wall:.0f} s wall ({d / wall:.0f}x real time), peak {mb:.0f} MB'
    )
    verdict = ('met' if mb <= 300 else 'NOT met') if d >= 10000 else 'not run (needs 10000 s)'
    print(f'target 10000 s within 300 MB: {verdict}')
    peaks = []
    with tempfile.TemporaryDirectory(prefix='memory_bench_') as tmp:
        for d in args.experiment:
            bag = os.path.join(tmp, f'bag_{d:g}')
            cmd = [exe, 'experiment', '--frequency', '1100', '--duration', repr(d)]
            mb, wall, out = child_peak([*cmd, '--bag', bag, '--json'])
            m = json.loads(out)
            peaks.append(mb)
            print(
                f'{"experiment":12s}{d:12g}{m["steps"]:14.3g}{mb:14.1f}{wall:10.1f}'
                f'   lockstep, recorded; RMS e {m["rms_error_m"] * 1e9:.2f} nm'
            )
            shutil.rmtree(bag, ignore_errors=True)
    if len(peaks) >= 2:
        grow = peaks[-1] - peaks[0]
        ok = peaks[-1] <= 300 and grow <= 0.05 * peaks[0]
        print(
            f'experiment peak RSS {peaks[0]:.0f} -> {peaks[-1]:.0f} MB from {args.experiment[0]:g}'
            f' to {args.experiment[-1]:g} s (target <= 300 MB, not growing): '
            + ('met' if ok else 'NOT met')
        )


if __name__ == '__main__':
    main()
