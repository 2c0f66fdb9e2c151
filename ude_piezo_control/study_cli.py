"""``ude-piezo compare`` and ``ude-piezo sweep``: argument parsing only (the work: `study`)."""

from __future__ import annotations

import argparse
import copy
from typing import Any, Callable

from .core.errors import ParameterError

UNITS = 'All values are SI (metres, volts, seconds); tables print nm and %.'


def _base_config(
    args: argparse.Namespace,
    config_from: Callable[[argparse.Namespace], Any],
    frequency_hz: float | None = None,
) -> Any:
    ns = copy.copy(args)
    ns.frequency = frequency_hz
    return config_from(ns)


def register(
    sub: Any,
    add_run_options: Callable[[argparse.ArgumentParser, float], None],
    config_from: Callable[[argparse.Namespace], Any],
    print_json: Callable[[dict[str, Any]], None],
) -> None:
    """Add the ``compare`` and ``sweep`` subcommands to the ``ude-piezo`` subparsers."""
    from .study import CONTROLLERS

    def cmd_compare(args: argparse.Namespace) -> int:
        from .study import compare, format_compare

        cfg = _base_config(args, config_from)
        result = compare(
            cfg,
            args.frequency,
            duration_s=args.duration,
            controllers=args.controllers or CONTROLLERS,
            tuned_mode='rescale' if args.no_tune else 'tune',
            progress=not args.no_progress,
        )
        if args.json:
            print_json(result)
        else:
            print(format_compare(result))
        return 0

    def cmd_sweep(args: argparse.Namespace) -> int:
        from . import study

        if args.workers < 1:
            raise ParameterError('--workers', args.workers, 'must be >= 1')
        progress = not args.no_progress
        if args.robustness:
            freq = args.frequency if args.frequency is not None else 1100.0
            cfg = _base_config(args, config_from, freq)
            result = study.robustness_map(
                cfg,
                freq,
                damping=args.dampings or study.MAP_DAMPING,
                resonance_factors=args.resonance_factors or study.MAP_RESONANCE_FACTORS,
                designs=args.designs,
                duration_s=args.duration,
                workers=args.workers,
                progress=progress,
            )
            if args.plot:
                result['plot'] = str(study.plot_map(result, args.plot))
            text = study.format_map(result)
        else:
            if args.frequency is not None:
                raise ParameterError(
                    '--frequency',
                    args.frequency,
                    "sets the robustness map's frequency; the frequency sweep takes --frequencies",
                )
            cfg = _base_config(args, config_from)
            result = study.frequency_sweep(
                cfg,
                args.frequencies or study.SWEEP_FREQUENCIES_HZ,
                controllers=args.controllers or CONTROLLERS,
                duration_s=args.duration,
                workers=args.workers,
                progress=progress,
            )
            if args.plot:
                result['plot'] = str(study.plot_sweep(result, args.plot))
            text = study.format_sweep(result)
        if args.json:
            print_json(result)
        else:
            print(text)
            if args.plot:
                print(f'plot: {result["plot"]}')
        return 0

    p = sub.add_parser(
        'compare',
        help='UDE designs and baselines side by side, one table',
        conflict_handler='resolve',
        description=(
            "Simulate every controller (ude:paper: the configured UDE, by default the paper's "
            'gains; ude:tuned: config/tuned_<preset>_<f>hz.yaml when it exists, else '
            'tune(); ude:conventional: first-order G_f; pid: Ziegler-Nichols PID; '
            'inverse-pi+pi: inverse Prandtl-Ishlinskii feedforward + PI) at every '
            '--frequency on the same plant and loop, and print one table of RMS e_m, '
            "max |e_m|, RMA and RMS e_r over the steady-state window. The baselines' e_m "
            "uses the UDE's reference model y_m. " + UNITS
        ),
    )
    add_run_options(p, 0.5)
    p.add_argument(
        '--frequency',
        type=float,
        nargs='+',
        default=[100.0, 1100.0],
        metavar='HZ',
        help='reference frequencies (default: 100 1100)',
    )
    p.add_argument(
        '--controllers',
        nargs='+',
        choices=CONTROLLERS,
        metavar='NAME',
        help='controllers to run (default: all: ' + ', '.join(CONTROLLERS) + ')',
    )
    p.add_argument(
        '--no-tune',
        action='store_true',
        help='without a tuned file for a frequency, rescale the nearest one '
        'instead of running the tuner',
    )
    p.add_argument('--no-progress', action='store_true', help='no progress bar on stderr')
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser(
        'sweep',
        help='frequency sweep, or robustness map (--robustness)',
        description=(
            'Frequency sweep (default): RMS e_m, RMS e_r and RMA of each controller against '
            'the reference frequency (default grid 10 Hz .. 2 kHz), as tables and with --plot '
            'a PNG. Each run lasts --duration or 10 periods, whichever is longer. The tuned UDE '
            'uses a tuned file at matching frequencies and rescales the nearest one elsewhere '
            "(said in each row's source). --robustness: stability and RMS e_m of the paper's "
            'and the tuned UDE over damping ratio x resonance frequency at --frequency '
            '(default 1100 Hz), table and heat map. Runs use the compiled core on --workers '
            'processes (default 2), progress bars on stderr. ' + UNITS
        ),
    )
    add_run_options(p, 0.2)
    p.add_argument(
        '--frequencies',
        type=float,
        nargs='+',
        metavar='HZ',
        help='reference frequencies of the sweep (default: 10 .. 2000 Hz, 14 points)',
    )
    p.add_argument(
        '--controllers',
        nargs='+',
        choices=CONTROLLERS,
        metavar='NAME',
        help='controllers (default: all: ' + ', '.join(CONTROLLERS) + ')',
    )
    p.add_argument('--plot', metavar='FILE', help='write the figure to FILE (PNG)')
    p.add_argument(
        '--workers',
        type=int,
        default=2,
        metavar='N',
        help='worker processes (default: %(default)s)',
    )
    p.add_argument(
        '--robustness',
        action='store_true',
        help='damping x resonance map instead of the frequency sweep',
    )
    p.add_argument(
        '--dampings',
        type=float,
        nargs='+',
        metavar='ZETA',
        help='damping ratios of the map (default: 0.03 .. 0.3, 8 values)',
    )
    p.add_argument(
        '--resonance-factors',
        type=float,
        nargs='+',
        metavar='X',
        help='resonance frequencies of the map as factors of 2900 Hz (default: 0.7 .. 1.3)',
    )
    p.add_argument(
        '--designs',
        nargs='+',
        default=['ude:paper', 'ude:tuned'],
        choices=['ude:paper', 'ude:tuned', 'ude:conventional'],
        metavar='NAME',
        help='designs of the map (default: ude:paper ude:tuned)',
    )
    p.add_argument('--no-progress', action='store_true', help='no progress bars on stderr')
    p.set_defaults(func=cmd_sweep)
