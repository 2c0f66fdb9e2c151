"""``ude-piezo``: command-line entry point. Argument parsing only; the work is in the layers."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from . import __version__
from .config import ConfigError
from .progress import ProgressBar

EPILOG_UNITS = 'All values are SI (metres, volts, seconds); tables print nm and um.'


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f'{self.prog}: error: {message} (see --help)\n')
        sys.exit(2)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def print_json(obj: dict[str, Any]) -> None:
    """Print one JSON object; non-finite numbers become null (strict JSON)."""
    print(json.dumps(_jsonable(obj), indent=2, sort_keys=True, allow_nan=False))


def _nm(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return 'inf'
    return f'{x * 1e9:10.2f} nm'


def format_metrics(m: dict[str, Any], title: str) -> str:
    """The metrics table printed by ``simulate`` and ``experiment``."""
    rma = m['rma']
    rma_text = f'{rma * 100:9.2f} %' if rma is not None and math.isfinite(rma) else 'inf'
    lines = [
        title,
        f'steady-state window: last {m["window_s"]:.4g} s of {m["steps"]} steps'
        f' at T_s = {m["sample_period_s"] * 1e6:g} us',
        f'{"":24s}{"e_r = y_r - y":>15s}{"e_m = y_m - y":>17s}',
        f'{"RMS":24s}{_nm(m["rms_ref_error_m"]):>15s}{_nm(m["rms_error_m"]):>17s}',
        f'{"max |.|":24s}{_nm(m["max_abs_ref_error_m"]):>15s}{_nm(m["max_abs_error_m"]):>17s}',
        f'{"RMA (max|e_m| / p-p y_r)":24s}{"":>15s}{rma_text:>17s}',
    ]
    if 'startup_max_abs_ref_error_m' in m:
        settle = m['settling_time_s']
        lines += [
            f'{"start-up max |e_r|":24s}{_nm(m["startup_max_abs_ref_error_m"]):>15s}'
            '  (first 10 ms)',
            f'{"settling time":24s}'
            + (f'{settle * 1e3:12.2f} ms' if settle is not None else f'{"not settled":>15s}')
            + '  (e_r per period within 2x its steady RMS)',
        ]
    st = m['stable']
    lines.append(f'{"stable":24s}{"yes" if st else ("NO" if st is False else "undecided"):>15s}')
    if m.get('stable_reason'):
        lines.append(f'{"  why":24s}{m["stable_reason"]}')
    if m.get('linear_stable') is not None:
        lines.append(
            f'{"linear loop":24s}{"stable" if m["linear_stable"] else "UNSTABLE":>15s}'
            f'  max|z| {m["max_abs_pole"]:.6f}'
        )
    for key, label in (
        ('steps_per_s', 'steps per second'),
        ('deadline_misses', 'deadline misses'),
    ):
        if key in m:
            lines.append(f'{label:24s}{m[key]:>15.6g}')
    return '\n'.join(lines)


#: ROS domains DDS can map to ports (Fast DDS: port 7400 + 250 d + ... must fit in 16 bits).
DOMAIN_ID_MAX = 232
#: A parameter YAML larger than this is not one (``/dev/zero`` would be read forever).
CONFIG_MAX_BYTES = 1 << 20


def domain_id_arg(text: str) -> int:
    """``--domain-id``: an integer 0..232, else one line naming the argument and the range."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f'{text!r} is not an integer (valid: 0..{DOMAIN_ID_MAX})'
        ) from None
    if not 0 <= value <= DOMAIN_ID_MAX:
        raise argparse.ArgumentTypeError(
            f'{value} is outside 0..{DOMAIN_ID_MAX} (ROS 2 recommends 0..101 on Linux)'
        )
    return value


def config_file_arg(text: str) -> str:
    """``--config``: a regular, readable file of at most 1 MiB."""
    import os
    import stat

    try:
        info = os.stat(text)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f'{text}: {exc.strerror}') from None
    if not stat.S_ISREG(info.st_mode):
        raise argparse.ArgumentTypeError(f'{text} is not a regular file (a ROS parameter YAML is)')
    if info.st_size > CONFIG_MAX_BYTES:
        raise argparse.ArgumentTypeError(
            f'{text} has {info.st_size} bytes; a parameter YAML has at most {CONFIG_MAX_BYTES}'
        )
    return text


def positive_seconds_arg(text: str) -> float:
    """A finite time > 0 in seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number of seconds') from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f'{text} must be a finite number of seconds > 0')
    return value


def _add_run_options(p: argparse.ArgumentParser, default_duration: float) -> None:
    from .core.plant import PRESETS

    p.add_argument(
        '--preset',
        default='default',
        choices=sorted(PRESETS),
        help='plant preset (default: %(default)s)',
    )
    p.add_argument(
        '--config',
        action='append',
        default=[],
        metavar='FILE',
        type=config_file_arg,
        help='ROS parameter YAML (node_name: ros__parameters: ...); repeatable, later files win',
    )
    p.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        dest='overrides',
        help='override one parameter, e.g. plant.damping_ratio=0.1 or '
        'controller.error_gain_per_s=1e5; repeatable',
    )
    p.add_argument(
        '--frequency',
        type=float,
        metavar='HZ',
        help='reference frequency, also the internal-model frequency '
        "(default: 1100, the paper's experiment)",
    )
    p.add_argument(
        '--duration',
        type=positive_seconds_arg,
        default=default_duration,
        metavar='S',
        help='simulated time in seconds (default: %(default)s)',
    )
    p.add_argument('--json', action='store_true', help='print one JSON object instead of a table')


def _add_domain_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        '--domain-id',
        type=domain_id_arg,
        metavar='N',
        help="ROS_DOMAIN_ID for this run (default: the environment's)",
    )


def _add_controller_option(p: argparse.ArgumentParser) -> None:
    from .core.controllers import CONTROLLER_TYPES, SUMMARIES

    p.add_argument(
        '--controller',
        choices=list(CONTROLLER_TYPES),
        metavar='TYPE',
        help='controller type: '
        + '; '.join(f'{k}: {v}' for k, v in SUMMARIES.items())
        + ". pid starts from the Ziegler-Nichols design on the plant's linear model, "
        "inverse-pi+pi from the Ziegler-Nichols PI and the plant's own hysteresis model "
        '(--set controller.proportional_gain_v_per_m=... etc. override it). Default: the '
        "config's controller_type, else ude",
    )


def _controller_design(controller_type: str, plant: Any) -> Any:
    """The design a type starts from on the configured plant (None: the type's defaults)."""
    if controller_type == 'pid':
        from .baselines.pid import ziegler_nichols_pid

        return ziegler_nichols_pid(plant)[0].as_dict()
    if controller_type == 'inverse-pi+pi':
        from .baselines import inverse_pi_parameters

        return inverse_pi_parameters(plant).as_dict()
    return None


def _config_from(args: argparse.Namespace, *, ude_only: str | None = None) -> Any:
    from .config import build_config
    from .core.errors import ParameterError

    ctype = getattr(args, 'controller', None)
    cfg = build_config(
        args.preset,
        args.config,
        args.overrides,
        args.frequency,
        controller_type=ctype,
        controller_design=_controller_design,
    )
    if ude_only is not None and cfg.controller_type != 'ude':
        raise ParameterError(
            'controller_type', cfg.controller_type, f'{ude_only} is for the UDE controller only'
        )
    for note in cfg.warnings():
        sys.stderr.write(f'warning: {note}\n')
    return cfg


def cmd_simulate(args: argparse.Namespace) -> int:
    """Run the offline closed loop and print its metrics."""
    from .analysis.runs import simulate_run

    cfg = _config_from(args)
    metrics = simulate_run(cfg, args.duration, engine=args.engine, trace=args.trace)
    if args.json:
        print_json(metrics)
    else:
        print(format_metrics(metrics, _title(cfg, args.duration, 'offline simulation')))
        if args.trace:
            print(f'trace: {args.trace}')
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run the three nodes over ROS topics and print the metrics."""
    from .config import default_bag_dir
    from .nodes.experiment import experiment_run
    from .nodes.graph import GraphError, RunInterrupted, stop_on_signals

    cfg = _config_from(args)
    bag = None if args.no_bag else (args.bag or default_bag_dir())
    try:
        with stop_on_signals():
            metrics = experiment_run(
                cfg,
                args.duration,
                mode=args.mode,
                processes=args.processes,
                bag_dir=bag,
                domain_id=args.domain_id,
            )
    except RunInterrupted as exc:
        counts = ', '.join(f'{k} {v}' for k, v in exc.counts.items()) or 'nothing'
        where = f'; bag {bag} closed and readable (ude-piezo analyze {bag})' if bag else ''
        sys.stderr.write(f'ude-piezo experiment: {exc}; recorded: {counts}{where}\n')
        return exc.exit_status
    except GraphError as exc:
        sys.stderr.write(f'ude-piezo experiment: error: {exc}\n')
        return 1
    if args.json:
        print_json(metrics)
    else:
        where = 'one process per node' if args.processes else 'one process, EventsExecutor'
        print(
            format_metrics(
                metrics, _title(cfg, args.duration, f'ROS graph ({args.mode}, {where})')
            )
        )
        print('recorded: ' + ', '.join(f'{k} {v}' for k, v in metrics['recorded'].items()))
        if bag:
            print(f'bag: {bag}')
    return 0


def excitation_from(args: argparse.Namespace, cfg: Any) -> Any:
    """The `ExcitationParameters` of ``excite``: --signal, then each --param KEY=VALUE."""
    import dataclasses

    from .config import parse_value
    from .core.errors import ParameterError
    from .core.excitation import ExcitationParameters

    fields = {f.name for f in dataclasses.fields(ExcitationParameters)}
    values: dict[str, Any] = {
        'signal': args.signal,
        'sample_period_s': cfg.sample_period_s,
        'input_voltage_min_v': cfg.plant.input_voltage_min_v,
        'input_voltage_max_v': cfg.plant.input_voltage_max_v,
    }
    for item in args.params:
        key, sep, text = item.partition('=')
        if not sep or key not in fields:
            raise ParameterError(
                'param', item, 'must be KEY=VALUE with KEY one of ' + ', '.join(sorted(fields))
            )
        values[key] = parse_value(text)
    for f in dataclasses.fields(ExcitationParameters):
        if f.type in (float, 'float') and isinstance(values.get(f.name), int):
            values[f.name] = float(values[f.name])
    return ExcitationParameters(**values)


def cmd_excite(args: argparse.Namespace) -> int:
    """Drive the simulated stage open loop with an excitation and record it."""
    from .config import default_bag_dir
    from .nodes.experiment import excite_run
    from .nodes.graph import GraphError, RunInterrupted, stop_on_signals

    cfg = _config_from(args)
    exc = excitation_from(args, cfg)
    bag = args.bag or default_bag_dir(prefix='excite')
    try:
        with stop_on_signals():
            out = excite_run(
                cfg, exc, args.duration, bag_dir=bag, domain_id=args.domain_id, mode=args.mode
            )
    except RunInterrupted as err:
        sys.stderr.write(f'ude-piezo excite: {err}; bag {bag} closed\n')
        return err.exit_status
    except GraphError as err:
        sys.stderr.write(f'ude-piezo excite: error: {err}\n')
        return 1
    out['excitation'] = exc.as_dict()
    if args.json:
        print_json(out)
    else:
        print(
            f'excitation {exc.signal} around {exc.offset_v:g} V, peak {exc.amplitude_v:g} V '
            f'(crest factor {out["crest_factor"]:.3g}), {out["steps"]} samples, '
            f'{out["steps"] / out["wall_s"]:.0f} steps/s'
        )
        print('recorded: ' + ', '.join(f'{k} {v}' for k, v in out['recorded'].items()))
        if out.get('deadline_misses') is not None:
            print(f'wall clock: {out["deadline_misses"]} deadline misses of the plant')
        print(f'bag: {bag}')
    return 0


def cmd_identify(args: argparse.Namespace) -> int:
    """Models of the stage from identification bags (resonance, PI hysteresis)."""
    import yaml

    from .analysis.identify_runs import IdentificationError, config_document, identify_bags
    from .bag.errors import BagError

    try:
        result = identify_bags(args.bags, plots_dir=args.plots)
    except (BagError, IdentificationError) as exc:
        sys.stderr.write(f'ude-piezo identify: error: {exc}\n')
        return 2
    if args.write_config:
        doc = config_document(result)
        if not doc['piezo_plant']['ros__parameters']:
            sys.stderr.write('ude-piezo identify: error: nothing identified to write\n')
            return 2
        Path(args.write_config).write_text(
            '# Identified by ude-piezo identify from: '
            + ', '.join(b['path'] for b in result['bags'])
            + '\n'
            + yaml.safe_dump(doc, sort_keys=False)
        )
        result['config'] = args.write_config
    if args.json:
        print_json(result)
        return 0
    lin, hyst, val = result['linear'], result['hysteresis'], result['validation']
    if lin:
        lo, hi = lin['natural_frequency_ci_hz']
        print(
            f'resonance {lin["natural_frequency_hz"]:.1f} Hz ({lo:.1f}..{hi:.1f}), damping '
            f'{lin["damping_ratio"]:.4f}, gain {lin["static_gain_m_per_v"] * 1e6:.4g} um/V, '
            f'delay {lin["delay_s"] * 1e6:.2f} us; fit {lin["fit_rms_error_db"]:.2f} dB RMS over '
            f'{lin["band_hz"][0]:g}..{lin["band_hz"][1]:g} Hz'
        )
    if hyst:
        print(
            f'PI hysteresis: {len(hyst["hysteresis_weights_m_per_v"])} operators, rate '
            f'coefficient {hyst["hysteresis_rate_coefficient_s"] * 1e6:.3g} us, small-signal '
            f'gain {hyst["small_signal_gain_m_per_v"] * 1e6:.4g} um/V, fit error '
            f'{hyst["fit_rms_error_percent"]:.3g} % RMS of p-p'
            + (f', held out ({val["bag"]}): {val["rms_error_percent"]:.3g} % RMS' if val else '')
        )
    for note in result['notes']:
        print(f'note: {note}')
    if args.write_config:
        print(f'plant and design-model sections written to {args.write_config}')
    for path in result.get('plots', []):
        print(f'figure: {path}')
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    """Metrics (and Fig. 6-style figures) of recorded runs, from the bags alone."""
    from .analysis.bagrun import load_run, run_metrics

    runs, results = [], []
    for path in args.bags:
        bar = _progress_bar(f'reading {path}', args.json)
        try:
            run = load_run(
                path,
                frequency_hz=args.frequency,
                sample_period_s=args.sample_period,
                progress=bar.update if bar else None,
            )
        finally:
            if bar:
                bar.close()
        runs.append(run)
        m = run_metrics(run)
        results.append(m)
        for warning in m['warnings']:
            sys.stderr.write(f'warning: {path}: {warning}\n')
    figures: list[str] = []
    if args.plots:
        from .analysis.figures import fig6

        figures = [str(p) for p in fig6(runs, args.plots)]
    if args.json:
        out = results[0] if len(results) == 1 else {'runs': results}
        if figures:
            out = dict(out, figures=figures)
        print_json(out)
        return 0
    for path, m in zip(args.bags, results):
        print(format_metrics(m, f'recorded run {path} ({m.get("mode") or "?"})'))
        print(
            f'  pairing: {m["pairing"]}, {m["paired_samples"]} samples paired'
            + (f', {m["dropped_samples"]} dropped at the end' if m['dropped_samples'] else '')
        )
        for note in m.get('assumptions') or []:
            print(f'  assumed: {note}')
        print()
    for f in figures:
        print(f'figure: {f}')
    return 0


def _progress_bar(desc: str, quiet: bool) -> 'ProgressBar | None':
    """A progress bar on stderr when it is a terminal (never in --json output)."""
    if quiet or not sys.stderr.isatty():
        return None
    return ProgressBar(desc, unit='msg', unit_scale=True)


def cmd_design(args: argparse.Namespace) -> int:
    """Linear design report (and optionally auto-tuning) of a controller on a plant preset."""
    from .design.report import design_report, format_report, jsonable, plot_design

    cfg = _config_from(args, ude_only='ude-piezo design')
    tuned = None
    if args.tune:
        from .core.errors import ParameterError
        from .design.tune import STARTUP_WEIGHT, tune, write_tuned_yaml

        freq = cfg.reference.frequency_hz
        harmonics = args.harmonics
        weight = STARTUP_WEIGHT if args.startup_weight is None else args.startup_weight
        if not (math.isfinite(weight) and weight >= 0.0):
            raise ParameterError('startup_weight', weight, 'must be >= 0')
        params, info = tune(
            cfg,
            freq,
            harmonics=harmonics,
            budget=args.budget,
            time_limit_s=args.time_limit,
            gain_margin_db=args.gain_margin,
            phase_margin_deg=args.phase_margin,
            duration_s=args.tune_duration,
            startup_weight=weight,
            seed=args.seed,
            first_order=args.first_order,
        )
        if not info['feasible']:
            sys.stderr.write(
                f'error: tuning found no design: {info["message"]} ({info["evaluations"]} '
                'evaluations); nothing written\n'
            )
            return 1
        cfg = type(cfg)(cfg.plant, params, cfg.reference, cfg.preset)
        out = args.output or f'config/tuned_{cfg.preset}_{freq:g}hz.yaml'
        write_tuned_yaml(
            cfg,
            out,
            comment=(
                f'ude-piezo design --tune --preset {cfg.preset} --frequency {freq:g}'
                + ''.join(f' --config {c}' for c in args.config or ())
                + ''.join(f' --set {o}' for o in args.overrides or ())
                + f' --tune-duration {args.tune_duration:g} --startup-weight {weight:g}'
                f' --budget {args.budget} --time-limit {args.time_limit:g} --seed {args.seed}'
                f' --first-order {args.first_order}\n'
                f'(tuning run of {args.tune_duration:g} s, stopped by {info["stopped_by"]}) '
                'RMS e_m '
                f'{info["rms_error_m"] * 1e9:.2f} nm, RMS e_r '
                f'{info["rms_ref_error_m"] * 1e9:.2f} nm, start-up max |e_r| '
                f'{info["startup_max_abs_ref_error_m"] * 1e9:.1f} nm (paper gains: RMS e_m '
                f'{info["paper_rms_error_m"] * 1e9:.2f} nm)'
            ),
        )
        tuned = dict(info, yaml=out)
    band = tuple(args.band) if args.band else None
    rep = design_report(cfg, delta=args.delta, band_hz=band)
    if tuned is not None:
        rep['tuning'] = tuned
    if args.plot:
        rep['plot'] = str(plot_design(cfg, args.plot, delta=args.delta))
    if args.json:
        print(json.dumps(jsonable(_jsonable(rep)), indent=2, sort_keys=True))
    else:
        print(format_report(rep))
        if tuned is not None:
            print(
                f'tuned: RMS e_m {tuned["rms_error_m"] * 1e9:.2f} nm '
                f"(paper's gains {tuned['paper_rms_error_m'] * 1e9:.2f} nm), "
                f'feasible: {tuned["feasible"]}; written to {tuned["yaml"]}'
            )
        if args.plot:
            print(f'plot: {rep["plot"]}')
    for w in rep.get('warnings', []):
        sys.stderr.write(f'warning: {w}\n')
    return 0


def cmd_bag_recover(args: argparse.Namespace) -> int:
    """Rewrite a bag whose writer was killed; say what was recovered and lost."""
    from .bag.recover import recover

    report = recover(args.bag)
    if args.json:
        print_json({k: (str(v) if hasattr(v, 'parts') else v) for k, v in vars(report).items()})
    else:
        print(report.summary())
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Publish recorded messages into a live graph; 0 only if every one was acknowledged."""
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future

    from .nodes import replay_node

    if not (math.isfinite(args.rate) and args.rate >= 0):
        raise ValueError(
            f'--rate {args.rate:g}: must be finite and >= 0 (0: as fast as the '
            'subscriptions acknowledge)'
        )
    for flag, value in (
        ('--ack-timeout', args.ack_timeout),
        ('--match-timeout', args.match_timeout),
    ):
        if value is not None and not value > 0:
            raise ValueError(f'{flag} {value:g}: must be > 0 s')
    topics = replay_node.topics_from_bag(args.bag, args.topics)
    mode = 'lockstep' if args.lockstep else ('fast' if args.rate == 0 else 'timed')
    node = None
    with replay_node.prompt_acknowledgements():
        ctx = Context()
        rclpy.init(context=ctx, domain_id=args.domain_id)
        try:
            node = replay_node.make_node(
                topics,
                mode=mode,
                rate=args.rate,
                clock=args.clock,
                min_subscribers=args.min_subscribers,
                ack_timeout_s=args.ack_timeout,
                match_timeout_s=args.match_timeout,
                context=ctx,
            )
            done = Future()
            node.on_finished = lambda: done.done() or done.set_result(True)
            ex = EventsExecutor(context=ctx)
            ex.add_node(node)
            sys.stderr.write(
                f'replaying {", ".join(t.name for t in topics)} from {args.bag} '
                f'({mode}); Ctrl-C stops\n'
            )
            try:
                while not done.done() and ctx.ok():
                    ex.spin_until_future_complete(done, timeout_sec=0.5)
            except KeyboardInterrupt:
                pass
            node.final_report()
            if not node.finished:
                sys.stderr.write(
                    'ude-piezo replay: interrupted before every message was sent '
                    'and acknowledged\n'
                )
                return 130
            if not node.ok:
                bad = [d.name for d in node.deliveries if not d.ok]
                sys.stderr.write(
                    'ude-piezo replay: delivery not confirmed for '
                    + (', '.join(bad) or '/clock')
                    + ' (exit status 1)\n'
                )
            return int(node.exit_code)
        finally:
            if node is not None:
                node.destroy_node()
            ctx.try_shutdown()


def _title(cfg: Any, duration: float, what: str) -> str:
    r = cfg.reference
    shape = (
        f'{r.frequency_hz:g} Hz {r.waveform}' if r.waveform in ('sine', 'triangle') else r.waveform
    )
    return (
        f'UDE control of the simulated P-753 (preset {cfg.preset}), {shape}, '
        f'{duration:g} s, {what}'
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``ude-piezo`` argument parser with every subcommand."""
    parser = _Parser(
        prog='ude-piezo',
        description=(
            'Output-feedback UDE control (Dai, Ren and Zhong) of a simulated PI P-753 '
            'nanopositioning stage. '
            + EPILOG_UNITS
            + ' ROS_AUTOMATIC_DISCOVERY_RANGE defaults to '
            'LOCALHOST when unset: no DDS traffic leaves this machine unless you set it.'
        ),
    )
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', parser_class=_Parser)
    sub.required = True

    p = sub.add_parser(
        'simulate',
        help='offline closed loop on the compiled core',
        description=(
            'Simulate the closed loop offline (no ROS) and print the tracking '
            'metrics over the steady-state window (the second half of the run, '
            "whole reference periods). Defaults: the paper's gains (Section "
            'IV.B), the default plant, 1100 Hz, 0.5 s. stable: see README '
            '(amplifier saturation, envelope growth, limit cycle, linear loop); '
            'undecided '
            '(null) when the window is too short. ' + EPILOG_UNITS
        ),
    )
    _add_run_options(p, 0.5)
    _add_controller_option(p)
    p.add_argument(
        '--engine',
        choices=['compiled', 'python'],
        default='compiled',
        help='numba kernel or the plain-Python steppers (default: %(default)s)',
    )
    p.add_argument(
        '--trace',
        metavar='FILE',
        help='also write every signal of the run, one record per sample (72 bytes), to FILE '
        "as a .npy structured array (np.load(FILE, mmap_mode='r')), written as the run goes; "
        'refused up front when it would not fit on the disk. Without it the metrics are '
        'computed streaming, in memory independent of --duration',
    )
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        'experiment',
        help='the three nodes in a ROS 2 graph, recorded',
        description=(
            'Run the plant, reference and controller nodes over std_msgs/Float64 '
            'topics for --duration, record the loop into a rosbag2 MCAP bag and '
            'print the same metrics as simulate, plus steps_per_s. lockstep '
            '(default): simulated time on /clock, sample-exact with simulate. '
            'wallclock: the plant samples on a wall timer; late commands are '
            'counted as deadline misses. ROS_AUTOMATIC_DISCOVERY_RANGE defaults '
            'to LOCALHOST: no DDS traffic leaves the machine. ' + EPILOG_UNITS
        ),
    )
    _add_run_options(p, 0.1)
    _add_controller_option(p)
    p.add_argument(
        '--mode',
        choices=['lockstep', 'wallclock'],
        default='lockstep',
        help='timing mode (default: %(default)s)',
    )
    p.add_argument(
        '--processes',
        action='store_true',
        help='each node in its own process, started from its executable '
        '(default: all nodes in this process on one EventsExecutor)',
    )
    p.add_argument(
        '--bag',
        metavar='DIR',
        help='bag directory to record into (default: a new runs/run-<time>)',
    )
    p.add_argument('--no-bag', action='store_true', help='do not record')
    _add_domain_option(p)
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser(
        'excite',
        help='drive the simulated stage open loop with an excitation, recorded (identification)',
        description=(
            'Identification run: the plant node and an excitation_source node (in place of the '
            'controller) over ROS topics, in lockstep (every sample exchanged) or wall clock '
            '(--mode wallclock: each node on its own timer, as against a stage driver; give a '
            'sample period rclpy can keep, e.g. 1 ms: --set C.sample_period_s=1e-3 for C = plant, '
            'controller and reference); the recorder '
            'writes /clock (lockstep), /voltage and /displacement. Signals '
            '(ude_piezo_control/core/excitation.py): multisine '
            '(Schroeder phases, on the frequency grid of --param period_s), random_phase, '
            'chirp (logarithmic), prbs (15-bit maximum-length), sine (slow, for the hysteresis '
            'loop). The command stays within the amplifier input limits. Against an outside '
            'stage driver, run the excitation_node executable with -p mode:=wallclock. '
            + EPILOG_UNITS
        ),
    )
    _add_run_options(p, 0.2)
    p.add_argument(
        '--signal',
        choices=['multisine', 'random_phase', 'chirp', 'prbs', 'sine'],
        default='multisine',
        help='the excitation (default: %(default)s)',
    )
    p.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        dest='params',
        help='an excitation parameter, e.g. amplitude_v=0.5, offset_v=3.0, f_min_hz=50, '
        'f_max_hz=10000, tones=60, period_s=0.02, frequency_hz=10, hold_s=2e-5, seed=0; '
        'repeatable (excitation_node --help lists them with units)',
    )
    p.add_argument(
        '--mode',
        choices=['lockstep', 'wallclock'],
        default='lockstep',
        help='timing mode (default: lockstep)',
    )
    p.add_argument(
        '--bag', metavar='DIR', help='bag directory (default: a new runs/excite-<time>)'
    )
    _add_domain_option(p)
    p.set_defaults(func=cmd_excite)

    p = sub.add_parser(
        'identify',
        help='the stage model from identification bags (resonance, PI hysteresis)',
        description=(
            'From bags with /voltage and /displacement (ude-piezo excite, or any producer: '
            'paired by time otherwise): the H1 frequency response with coherence and a ZOH '
            'resonance fit (natural frequency, damping, gain, delay, ~95 %% intervals, fit '
            'error in dB, a test for a second mode) from the first broadband record; '
            'rate-dependent PI hysteresis weights by NNLS from the slow-sine records (in the '
            'recorded volts; the rate coefficient when they have two frequencies or more), '
            'through the identified resonance, the LAST sine record held out and predicted. '
            '--write-config writes a piezo_plant section (ude-piezo simulate --config FILE) '
            'and the controller design model (ude_controller design_model.*). '
            'See ude_piezo_control/analysis/identify_runs.py.'
        ),
    )
    p.add_argument('bags', nargs='+', metavar='BAG', help='bag directories or .mcap files')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument(
        '--write-config',
        metavar='FILE',
        help='write the identified piezo_plant section and design_model of ude_controller',
    )
    p.add_argument(
        '--plots',
        metavar='DIR',
        help='write bode.png (response, coherence, fit) and hysteresis.png (loops) into DIR',
    )
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser(
        'design',
        help='linear design report, margins, tuning',
        description=(
            'Linearise the loop (hysteresis slope range, resonance, one-sample '
            'delay, at T_s) and report discrete closed-loop poles, gain and '
            'phase margins (python-control), |Hd| at w and its harmonics, '
            'condition (25) for --delta over --band, and with --plot the Bode '
            "magnitudes of 1 - Gf, 1/(s+k) and Hd (the paper's Fig. 6, 4th "
            'column). Warns when the design is unstable on the plant. --tune '
            'chooses k, alpha, alpha_n, beta_n for best RMS error under the '
            'margins on every preset, and writes a YAML file for the nodes.'
        ),
    )
    _add_run_options(p, 0.1)
    p.add_argument(
        '--delta',
        type=float,
        default=1e-6,
        help="tolerance of condition (25) (default: the paper's 1e-6)",
    )
    p.add_argument(
        '--band',
        type=float,
        nargs=2,
        metavar=('F1', 'F2'),
        help='band of condition (25) in Hz (default: the internal-model frequency)',
    )
    p.add_argument('--plot', metavar='FILE', help='write the Bode magnitudes to FILE (PNG)')
    p.add_argument('--tune', action='store_true', help='auto-tune the controller first')
    p.add_argument(
        '--harmonics',
        type=int,
        nargs='+',
        metavar='N',
        help='harmonics of the tuned internal model (default: chosen by the tuner)',
    )
    p.add_argument('--budget', type=int, default=300, help='tuning evaluations (default 300)')
    p.add_argument(
        '--time-limit',
        type=float,
        default=55.0,
        metavar='S',
        help='tuning wall-time limit (default 55 s; 0: none, so the budget alone ends the '
        'search and two tunes with the same seed and budget give the same design)',
    )
    p.add_argument('--seed', type=int, default=0, help='seed of the initial simplex (default 0)')
    p.add_argument(
        '--first-order',
        choices=('derive', 'keep'),
        default='derive',
        help="a, b of the first-order model: derive them from the design model by the paper's "
        'Remark 5 (default), or keep the configured ones',
    )
    p.add_argument(
        '--gain-margin',
        type=float,
        default=6.0,
        metavar='DB',
        help='required gain margin (default 6 dB)',
    )
    p.add_argument(
        '--phase-margin',
        type=float,
        default=30.0,
        metavar='DEG',
        help='required phase margin (default 30 deg)',
    )
    p.add_argument(
        '--startup-weight',
        type=float,
        default=None,
        metavar='W',
        help="weight of the whole run's RMS e_r (start-up included) in the tuning objective "
        'RMS e_m + W RMS_run e_r (default 0.05; 0: the steady state only)',
    )
    p.add_argument(
        '--tune-duration',
        type=positive_seconds_arg,
        default=0.1,
        metavar='S',
        help='simulated seconds of each tuning run (default 0.1; the steady state is its '
        'second half, so a reference.ramp_in_s soft start must end before it)',
    )
    p.add_argument(
        '--output', metavar='FILE', help='tuned YAML (default: config/tuned_<preset>_<f>hz.yaml)'
    )
    p.set_defaults(func=cmd_design)

    p = sub.add_parser(
        'analyze',
        help='metrics and figures of recorded runs (bags)',
        description=(
            'Compute the metrics of simulate (same JSON keys) from rosbag2 bags '
            'alone, and with --plots write a figure in the style of the '
            "paper's Fig. 6, one row per bag: output vs reference, the "
            'compensated hysteresis loop, the tracking error, and the Bode '
            'magnitudes of 1 - Gf, 1/(s+k) and Hd of the recorded design. '
            'Bags from other producers need /reference and /displacement; '
            'what had to be assumed is reported.'
        ),
    )
    p.add_argument('bags', nargs='+', metavar='BAG', help='bag directory or .mcap file')
    p.add_argument('--json', action='store_true', help='print JSON instead of tables')
    p.add_argument('--plots', metavar='DIR', help='write the figure (fig6.png) into DIR')
    p.add_argument(
        '--frequency',
        type=float,
        metavar='HZ',
        help='reference frequency if the bag does not say (default: estimated)',
    )
    p.add_argument(
        '--sample-period',
        type=float,
        metavar='S',
        help='sample period if the bag does not say (default: from log times)',
    )
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser(
        'replay',
        help="publish a bag's messages into a live graph",
        description=(
            'Publish recorded messages unchanged (serialized CDR). --lockstep: '
            "driven by a live plant's /clock, the messages of sample k at tick "
            'k (e.g. a recorded /reference into a live controller and plant). '
            '--rate R: at the recorded times scaled by R (0: as fast as '
            'the subscriptions acknowledge). --clock: also publish /clock '
            '(timed and fast modes). Reliable publishers (KEEP_LAST 10000); at '
            'most 1000 messages per topic go out beyond the last confirmed '
            'acknowledgement, and the command ends once everything is '
            'acknowledged. It prints per topic how many were published and '
            'whether all were acknowledged; exit status 1 when not (no '
            'subscription matched, one matched late or left, a best-effort or '
            'QoS-incompatible one, no acknowledgement within --ack-timeout), 130 '
            'when interrupted. '
            'ROS_AUTOMATIC_DISCOVERY_RANGE defaults to LOCALHOST.'
        ),
    )
    p.add_argument('bag', help='bag directory or .mcap file')
    p.add_argument(
        '--topics', nargs='+', metavar='TOPIC', help='topics to replay (default: all but /clock)'
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument('--rate', type=float, default=1.0, help='time scale (default 1.0; 0: fast)')
    g.add_argument('--lockstep', action='store_true', help='one sample per live /clock tick')
    p.add_argument('--clock', action='store_true', help='publish /clock too')
    p.add_argument(
        '--min-subscribers',
        type=int,
        default=1,
        metavar='N',
        help='matched subscriptions per topic before the first message (default 1)',
    )
    p.add_argument(
        '--match-timeout',
        type=float,
        metavar='S',
        help='give up (exit 1) when they have not matched after S s (default: wait)',
    )
    p.add_argument(
        '--ack-timeout',
        type=float,
        default=10.0,
        metavar='S',
        help='give up on a topic (exit 1) when what it sent is not acknowledged '
        'within S s (default 10)',
    )
    p.add_argument(
        '--domain-id', type=domain_id_arg, metavar='N', help='ROS_DOMAIN_ID for this run (0..232)'
    )
    p.set_defaults(func=cmd_replay)

    try:
        from .study_cli import register
    except ImportError:  # the comparison/sweep commands are optional
        pass
    else:
        register(sub, _add_run_options, _config_from, print_json)

    p = sub.add_parser('bag', help='bag maintenance', description='Bag maintenance.')
    bag_sub = p.add_subparsers(dest='bag_command', metavar='ACTION', parser_class=_Parser)
    bag_sub.required = True
    r = bag_sub.add_parser(
        'recover',
        help='recover a bag whose recorder was killed',
        description=(
            'Read every complete chunk of a bag whose writer died (no '
            'footer), rewrite a finished bag in place (the damaged file is '
            'kept as *.damaged) and report messages recovered and lost.'
        ),
    )
    r.add_argument('bag', help='bag directory or .mcap file')
    r.add_argument('--json', action='store_true', help='print the report as JSON')
    r.set_defaults(func=cmd_bag_recover)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, run, and turn expected errors into one line and exit status 2."""
    import os

    # DDS stays on loopback unless the user set the variable (say so in --help).
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    from .core.errors import ParameterError

    try:
        return func(args)
    except (ParameterError, ConfigError, ValueError) as exc:
        sys.stderr.write(f'ude-piezo {args.command}: error: {exc}\n')
        return 2
    except OSError as exc:
        sys.stderr.write(f'ude-piezo {args.command}: error: {exc}\n')
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f'ude-piezo {args.command}: interrupted\n')
        return 130


if __name__ == '__main__':
    sys.exit(main())
