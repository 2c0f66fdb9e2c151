"""Offline analysis of recorded runs: bag -> metrics equal the live run's; Fig. 6 renders."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bag_samples import float64_cdr
from foreign_bags import write_timed_bag

from ude_piezo_control.analysis.bagrun import (
    LOOP_TOPICS,
    RecordedRun,
    analyze,
    estimate_frequency_hz,
    load_run,
    run_metrics,
)
from ude_piezo_control.analysis.runs import build_reference, simulate_run
from ude_piezo_control.bag.errors import BagError
from ude_piezo_control.config import build_config
from ude_piezo_control.core.simulate import SimulationResult, simulate
from ude_piezo_control.nodes.experiment import experiment_run

DURATION_S = 0.05
START_NS = 1_700_000_000_000_000_000
#: Keys of ``ude-piezo simulate --json`` that a bag determines.
TRACKING_KEYS = (
    'rms_error_m',
    'max_abs_error_m',
    'rma',
    'rms_ref_error_m',
    'max_abs_ref_error_m',
    'stable',
    'frequency_hz',
    'sample_period_s',
    'steps',
    'window_s',
    'window_start_s',
)
RUN_KEYS = TRACKING_KEYS + ('saturated_samples', 'preset', 'waveform', 'duration_s')


def assert_same(
    got: dict[str, Any], want: dict[str, Any], keys: tuple[str, ...], rel: float = 1e-12
) -> None:
    for key in keys:
        g, w = got[key], want[key]
        if isinstance(w, float) and not isinstance(w, bool):
            assert isinstance(g, float) and math.isclose(g, w, rel_tol=rel, abs_tol=0.0), (
                f'{key}: {g!r} != {w!r}'
            )
        else:
            assert g == w, f'{key}: {g!r} != {w!r}'


@pytest.fixture(scope='module')
def sim_1100() -> tuple[Any, SimulationResult, dict[str, Any]]:
    cfg = build_config(frequency_hz=1100.0)
    result = simulate(cfg.plant, cfg.controller, build_reference(cfg), DURATION_S)
    return cfg, result, simulate_run(cfg, DURATION_S)


# -- (a) a bag of ude-piezo experiment ----------------------------------------------------------


def test_experiment_bag_gives_the_live_and_the_offline_metrics(
    tmp_path: Path, domain_id: int
) -> None:
    cfg = build_config(frequency_hz=1100.0)
    bag = tmp_path / 'run'
    live = experiment_run(cfg, DURATION_S, bag_dir=str(bag), domain_id=domain_id)
    progress: list[tuple[int, int]] = []
    got = analyze(bag, progress=lambda n, total: progress.append((n, total)))
    assert_same(got, live, RUN_KEYS)
    offline = simulate_run(cfg, DURATION_S)
    assert_same(got, offline, RUN_KEYS)
    assert set(offline) <= set(got)
    assert got['controller_state_max'] is None and got['engine'] is None  # not recorded
    steps = int(round(DURATION_S / cfg.sample_period_s))
    # Lockstep: the loop's topics per sample, the diagnostics in blocks (counted in samples).
    core = ('/reference', '/displacement', '/voltage')
    assert got['recorded'] == {**{t: steps for t in core}, '/ude_controller/diagnostics': steps}
    assert got['missing_topics'] == [] and got['assumptions'] == [] and got['warnings'] == []
    assert (got['pairing'], got['paired_samples'], got['dropped_samples']) == ('sample', steps, 0)
    assert got['unpaired_samples'] == {t: 0 for t in LOOP_TOPICS.values()}
    assert (
        got['sample_period_source'],
        got['frequency_source'],
        got['reference_model_source'],
        got['config_source'],
    ) == ('run info', 'run info', 'recorded', 'run info')
    blocks = -(-steps // 1000)
    assert progress[-1] == (4 * steps + blocks,) * 2  # loop topics, /clock, diagnostics read
    run = load_run(bag)
    assert run.config == cfg  # rebuilt field by field from the nodes' parameters
    assert run.mode == 'lockstep' and run.package_version is not None
    assert str(bag) in run.source


# -- (b) a bag from another producer --------------------------------------------------------------


def write_rosbags_bag(
    path: Path,
    signals: dict[str, np.ndarray],
    period_ns: int = 10_000,
    use_typestore: bool = True,
    start_ns: int = START_NS,
) -> Path:
    """A rosbag2 MCAP bag written by rosbags' own Writer (no run info)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    float64 = store.types['std_msgs/msg/Float64']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, values in signals.items():
            conn = writer.add_connection(topic, 'std_msgs/msg/Float64', typestore=store)
            for k, v in enumerate(values.tolist()):
                data = (
                    store.serialize_cdr(float64(data=v), conn.msgtype)
                    if use_typestore
                    else float64_cdr(v)
                )
                writer.write(conn, start_ns + k * period_ns, data)
    return path


@pytest.mark.parametrize('given_ts', [True, False], ids=['period-given', 'period-from-log-times'])
def test_foreign_bag_with_recorded_reference_model(
    tmp_path: Path, sim_1100: Any, given_ts: bool
) -> None:
    _cfg, res, offline = sim_1100
    bag = write_rosbags_bag(
        tmp_path / 'rb',
        {
            '/reference': res.reference_m,
            '/displacement': res.measurement_m,
            '/ude_controller/reference_model': res.reference_model_m,
        },
        use_typestore=given_ts,
    )
    got = analyze(bag, frequency_hz=1100.0, sample_period_s=1e-5 if given_ts else None)
    assert_same(got, offline, TRACKING_KEYS)
    assert got['sample_period_s'] == 1e-5
    assert got['sample_period_source'] == ('given' if given_ts else 'log times')
    assert got['frequency_source'] == 'given'
    assert got['reference_model_source'] == 'recorded'
    assert got['config_source'] == 'default'
    assert got['missing_topics'] == [
        '/voltage',
        '/ude_controller/tracking_error',
        '/ude_controller/disturbance_estimate',
    ]
    assert got['saturated_samples'] is None  # no /voltage: not checked, and said so
    assert any('/voltage' in a for a in got['assumptions'])
    assert got['preset'] is None and got['waveform'] is None


def test_foreign_bag_without_reference_model_or_frequency(tmp_path: Path, sim_1100: Any) -> None:
    _cfg, res, offline = sim_1100
    bag = write_rosbags_bag(
        tmp_path / 'rb',
        {
            '/reference': res.reference_m,
            '/displacement': res.measurement_m,
            '/voltage': res.command_v,
        },
    )
    got = analyze(bag)
    assert got['reference_model_source'] == 'computed'
    assert got['frequency_source'] == 'estimated'
    assert got['sample_period_source'] == 'log times'
    # A pure sine: the least-squares refinement finds its frequency to ~1e-10.
    assert math.isclose(got['frequency_hz'], 1100.0, rel_tol=1e-8)
    # y_m recomputed with the default reference model is the controller's to rounding.
    assert_same(got, offline, tuple(k for k in TRACKING_KEYS if k != 'frequency_hz'), rel=1e-9)
    assert got['saturated_samples'] == 0 and got['stable']
    text = ' '.join(got['assumptions'])
    assert 'estimated' in text and 'y_m computed' in text and 'default controller' in text
    run = load_run(bag)
    assert np.allclose(
        run.signals['reference_model_m'], res.reference_model_m, rtol=0.0, atol=1e-18
    )


def test_frequency_estimate_of_few_periods() -> None:
    t = np.arange(2000) * 1e-5  # two periods of 100 Hz
    assert math.isclose(
        estimate_frequency_hz(1e-6 * (1 + np.sin(2 * np.pi * 100 * t)), 1e-5), 100.0, rel_tol=1e-7
    )
    assert estimate_frequency_hz(np.full(100, 3.0), 1e-5) is None


def test_foreign_bag_missing_topics_and_unequal_counts(tmp_path: Path) -> None:
    y = np.linspace(0.0, 1e-6, 50)
    only_y = write_rosbags_bag(tmp_path / 'only_y', {'/displacement': y})
    with pytest.raises(BagError, match=r'only_y.*missing topic\(s\) /reference'):
        analyze(only_y)
    t = START_NS + 10_000 * np.arange(50)
    disjoint = write_timed_bag(
        tmp_path / 'disjoint', {'/reference': (t, y), '/displacement': (t + 10**9, y)}
    )  # 1 s later: no overlap
    with pytest.raises(BagError, match=r'disjoint.*cannot pair samples.*do not overlap'):
        analyze(disjoint)


# -- (c) Fig. 6 -------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def two_runs() -> list[RecordedRun]:
    runs = []
    for f in (100.0, 1100.0):
        cfg = build_config(frequency_hz=f)
        res = simulate(cfg.plant, cfg.controller, build_reference(cfg), 0.03)
        runs.append(RecordedRun.from_simulation(res, cfg))
    return runs


def test_fig6_axes_labels_and_lines(two_runs: list[RecordedRun]) -> None:
    from ude_piezo_control.analysis.figures import fig6_figure

    fig = fig6_figure(two_runs)
    assert len(fig.axes) == 8
    assert tuple(fig.get_size_inches()) == (16.0, 8.0)
    for row, run in enumerate(two_runs):
        out, loop, err, bode = fig.axes[4 * row : 4 * row + 4]
        f_text = f'{run.frequency_hz:g} Hz'
        assert (out.get_xlabel(), out.get_ylabel()) == ('time $t$ (ms)', 'displacement ($\\mu$m)')
        assert [ln.get_label() for ln in out.lines] == ['$y_r$', '$y_m$', '$y$']
        assert (loop.get_xlabel(), loop.get_ylabel()) == (
            'reference $y_r$ ($\\mu$m)',
            'output $y$ ($\\mu$m)',
        )
        assert len(loop.lines) == 2  # y vs y_r and the diagonal
        assert err.get_ylabel() == 'tracking error $e$ (nm)'
        rms_nm = run_metrics(run)['rms_error_m'] * 1e9
        assert f_text in err.get_title() and f'RMS {rms_nm:.2f} nm' in err.get_title()
        # The plotted errors are y_r - y and y_m - y in nm over the last periods of the window.
        er_line, e_line = err.lines[:2]
        assert [er_line.get_label(), e_line.get_label()] == ['$e_r = y_r - y$', '$e = y_m - y$']
        rms_r_nm = run_metrics(run)['rms_ref_error_m'] * 1e9
        assert f'RMS $e_r$ {rms_r_nm:.2f} nm' in err.get_title()
        n = run.steps
        shown = e_line.get_ydata()
        s = run.signals
        assert np.allclose(
            shown, (s['reference_model_m'] - s['measurement_m'])[n - shown.size :] * 1e9
        )
        shown_r = er_line.get_ydata()
        assert np.allclose(
            shown_r, (s['reference_m'] - s['measurement_m'])[n - shown_r.size :] * 1e9
        )
        assert (bode.get_xscale(), bode.get_xlabel(), bode.get_ylabel()) == (
            'log',
            'frequency (Hz)',
            'magnitude (dB)',
        )
        omg, err_dyn, hd = bode.lines[:3]
        assert [ln.get_label() for ln in (omg, hd)] == ['$1 - G_f(s)$', '$H_d(s)$']
        # |H_d| = |1 - G_f| |1/(s + k)| -> dB add; 1/(j 2 pi + k) at 1 Hz is -20 log10(2e5).
        assert np.allclose(hd.get_ydata(), omg.get_ydata() + err_dyn.get_ydata())
        assert math.isclose(err_dyn.get_ydata()[0], -20 * math.log10(2e5), abs_tol=1e-6)
        marks = [ln for ln in bode.lines if ln.get_label().startswith('internal model')]
        assert len(marks) == 1 and marks[0].get_xdata()[0] == run.frequency_hz
        assert f_text in out.get_title() and f_text in bode.get_title()


def test_fig6_writes_a_png_of_the_expected_size(
    two_runs: list[RecordedRun], tmp_path: Path
) -> None:
    import matplotlib.image

    from ude_piezo_control.analysis.figures import fig6

    written = fig6(two_runs, tmp_path / 'plots')
    assert written == [tmp_path / 'plots' / 'fig6.png']
    image = matplotlib.image.imread(written[0])
    assert image.shape[:2] == (2 * 4 * 120, 16 * 120)
    assert float(np.std(image[..., :3])) > 0.05  # something was drawn
    assert fig6(two_runs[:1], tmp_path / 'one.png') == [tmp_path / 'one.png']
    assert matplotlib.image.imread(tmp_path / 'one.png').shape[:2] == (4 * 120, 16 * 120)


def test_analysis_modules_import_no_matplotlib_or_rclpy() -> None:
    code = (
        'import sys\n'
        'import ude_piezo_control.analysis.bagrun, ude_piezo_control.analysis.figures\n'
        'print(sorted(m for m in sys.modules\n'
        '             if m.split(".")[0] in {"matplotlib", "rclpy", "std_msgs"}))\n'
    )
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == '[]'


# -- (d) bad input -------------------------------------------------------------------------------


def test_truncated_bag_gives_bag_error_naming_the_file(tmp_path: Path, sim_1100: Any) -> None:
    _cfg, res, _offline = sim_1100
    bag = write_rosbags_bag(
        tmp_path / 'cut',
        {'/reference': res.reference_m[:500], '/displacement': res.measurement_m[:500]},
    )
    mcap = next(bag.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(BagError) as info:
        analyze(bag)
    message = str(info.value)
    assert str(mcap) in message and 'truncated' in message and '\n' not in message
    with pytest.raises(BagError, match='frequency_hz = -1.0'):
        analyze(bag, frequency_hz=-1.0)
