#!/usr/bin/env python3
"""Real-time factor of the compiled loop against what a Python control engineer would use.

The loop: 1 s of simulated time at 100 kHz (T_s = 10 us), the default P-753 plant with N = 10
play operators, the paper's controller at 1100 Hz (the default UDE design), a 1100 Hz sine.

- ``compiled``: ``simulate()`` on the discretised models (reference evaluation, noise, output
  allocation and the chunked kernel calls included; the one-off discretisation, which numpy's
  threaded BLAS makes slow on a loaded machine, is timed on its own line).
- ``kernel alone``: the same chunked ``run_loop`` calls with the reference evaluated and the
  output memory touched beforehand (what the loop itself costs).
- ``python``: the plain-Python steppers the ROS nodes use (``engine='python'``).
- ``python-control``: ``control.input_output_response`` on an interconnection of two discrete
  ``NonlinearIOSystem`` blocks, written here from the documented equations (plant: DAC delay,
  amplifier saturation, rate-dependent Prandtl-Ishlinskii model eq. (31)-(32), the resonance
  discretised by ``control.c2d`` (ZOH), sensor quantiser; controller: the difference equations
  of ``core/ude.py``). It is run for a shorter time (``--control-steps``) and scaled to steps/s;
  its trajectory is checked against ours first.

The kernel is compiled (and its cache warmed) before timing; each engine is timed as the best
of several repeats.
"""

import argparse
import math
import time

import control
import numpy as np

from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.simulate import (
    CHUNK,
    ClosedLoop,
    _run_compiled,
    signal_buffers,
    simulate,
)
from ude_piezo_control.core.ude import ControllerParameters

#: python-control's trajectory must match ours to this many sensor LSBs (and the command to
#: this many volts): the two discretisations of the resonance differ in the last bits, which
#: the quantiser can turn into one LSB at a rounding boundary.
MATCH_LSB = 1.0
MATCH_V = 1e-6


def best_time(run, repeats):
    """(best wall time, last result) of ``run()`` over ``repeats`` calls."""
    times = []
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - t0)
    return min(times), result


def kernel_only(pm, cd, ref, steps):
    """Wall time of the kernel calls alone (reference and buffers prepared beforehand)."""
    loop = ClosedLoop(pm, cd, ref)
    out = signal_buffers(steps, pm.sample_period_s)
    out.reference_m[:] = ref(np.arange(steps) * pm.sample_period_s)
    for x in (out.measurement_m, out.position_m):
        x.fill(0.0)  # touch the pages: allocation is simulate()'s cost, not the kernel's
    none = np.zeros(0)
    t0 = time.perf_counter()
    for a in range(0, steps, CHUNK):
        b = min(steps, a + CHUNK)
        outs = (
            out.measurement_m[a:b],
            out.command_v[a:b],
            out.reference_model_m[a:b],
            out.tracking_error_m[a:b],
            out.position_m[a:b],
            out.disturbance_estimate[a:b],
            out.unsaturated_command_v[a:b],
        )
        _run_compiled(loop, out.reference_m[a:b], none, none, none, outs)
    return time.perf_counter() - t0


def control_model(plant, ctrl_params, cd):
    """The closed loop as python-control blocks: (interconnected system, LSB in metres)."""
    ts = plant.sample_period_s
    wn = 2.0 * math.pi * plant.resonance_frequency_hz
    zeta = plant.damping_ratio
    res = control.c2d(control.tf([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]), ts, 'zoh')
    lin = control.ss(res)
    a_d, b_d, c_d = np.asarray(lin.A), np.asarray(lin.B).ravel(), np.asarray(lin.C).ravel()
    nx = a_d.shape[0]
    alpha = np.asarray(plant.hysteresis_thresholds_v, float)
    weight = np.asarray(plant.hysteresis_weights_m_per_v, float)
    a0 = plant.hysteresis_linear_gain_m_per_v
    beta = plant.hysteresis_rate_coefficient_s
    nop = alpha.size
    delay = plant.input_delay_samples
    lsb = plant.sensor_resolution_m
    gain = plant.amplifier_gain
    vlo, vhi = plant.input_voltage_min_v, plant.input_voltage_max_v
    # Plant state: linear stage x, play operators w, previous piezo voltage, started, DAC queue.
    i_w, i_v, i_s, i_q = nx, nx + nop, nx + nop + 1, nx + nop + 2

    def plant_update(t, x, u, params):
        x = np.asarray(x, float)
        queue = x[i_q : i_q + delay]
        ua = min(max(float(u[0]), vlo), vhi)
        applied = queue[0] if delay else ua
        v = gain * applied
        w = x[i_w : i_w + nop].copy()
        if x[i_s] == 0.0:
            w = np.maximum(v - alpha, np.minimum(v + alpha, 0.0))  # eq. (31) at t = 0
        else:
            r_i = alpha + beta * abs(v - x[i_v]) / ts
            if v > x[i_v]:
                w = np.maximum(v - r_i, w)
            elif v < x[i_v]:
                w = np.minimum(v + r_i, w)
        h = a0 * v + float(np.dot(weight, w))  # eq. (32)
        out = np.empty_like(x)
        out[:nx] = a_d @ x[:nx] + b_d * h
        out[i_w : i_w + nop] = w
        out[i_v] = v
        out[i_s] = 1.0
        out[i_q : i_q + delay] = np.append(queue[1:], ua) if delay else queue
        return out

    def plant_output(t, x, u, params):
        y = float(c_d @ np.asarray(x, float)[:nx])
        return [lsb * math.floor(y / lsb + 0.5) if lsb else y]

    plant_sys = control.NonlinearIOSystem(
        plant_update,
        plant_output,
        inputs=['u'],
        outputs=['y'],
        states=nx + nop + 2 + delay,
        dt=ts,
        name='plant',
    )
    p = ctrl_params
    m = cd.order
    k_e, am, bm = p.error_gain_per_s, p.reference_model_pole_rad_s, p.reference_model_gain_rad_s

    def ctrl_signals(x, u):
        """(u*, sat(u*), v, y_m) of the UDE difference equations (core/ude.py notes)."""
        r, y = float(u[0]), float(u[1])
        ym = cd.ref_phi * x[m] + cd.ref_gamma0 * x[m + 1] + cd.ref_gamma1 * r
        v = (k_e - am) * ym + bm * r
        ustar = float(cd.c @ x[:m]) + cd.d_y * y + cd.d_v * v
        return ustar, min(max(ustar, p.voltage_min_v), p.voltage_max_v), v, ym

    def ctrl_update(t, x, u, params):
        x = np.asarray(x, float)
        ustar, cmd, v, ym = ctrl_signals(x, u)
        out = np.empty_like(x)
        y = float(u[1])
        out[:m] = cd.phi @ x[:m] + cd.gamma_y * y + cd.gamma_v * v + cd.gamma_aw * (cmd - ustar)
        out[m], out[m + 1] = ym, float(u[0])
        return out

    def ctrl_output(t, x, u, params):
        return [ctrl_signals(np.asarray(x, float), u)[1]]

    ctrl_sys = control.NonlinearIOSystem(
        ctrl_update,
        ctrl_output,
        inputs=['r', 'y'],
        outputs=['u'],
        states=m + 2,
        dt=ts,
        name='ude',
    )
    loop = control.interconnect(
        [plant_sys, ctrl_sys], inplist=['ude.r'], outlist=['plant.y', 'ude.u'], dt=ts
    )
    return loop, lsb


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=1.0, help='simulated seconds (default 1)')
    ap.add_argument('--repeats', type=int, default=5, help='repeats per engine (default 5)')
    ap.add_argument(
        '--control-steps',
        type=int,
        default=2000,
        help="samples of python-control's run (default 2000), scaled to steps/s",
    )
    args = ap.parse_args()
    plant = preset('default')
    assert plant.hysteresis().operators == 10
    ctrl = ControllerParameters(internal_model_frequency_hz=1100.0)
    ref = Sine(1100.0)
    td, (pm, cd) = best_time(lambda: (plant.model(), ctrl.discretise()), args.repeats)
    simulate(pm, cd, ref, steps=100)  # compile / load the cache
    tc, rc = best_time(lambda: simulate(pm, cd, ref, args.duration), args.repeats)
    tk = min(kernel_only(pm, cd, ref, rc.steps) for _ in range(args.repeats))
    tp, rp = best_time(
        lambda: simulate(pm, cd, ref, args.duration, engine='python'), max(1, args.repeats // 3)
    )
    same = all(
        np.array_equal(getattr(rc, f), getattr(rp, f))
        for f in ('measurement_m', 'command_v', 'reference_model_m', 'disturbance_estimate')
    )
    steps = rc.steps
    # python-control on a shorter run; its trajectory first.
    n_c = min(args.control_steps, steps)
    sys_c, lsb = control_model(plant, ctrl, cd)
    t_c = np.arange(n_c) * pm.sample_period_s
    t_run, resp = best_time(
        lambda: control.input_output_response(sys_c, t_c, ref(t_c)), max(1, args.repeats // 3)
    )
    y_c, u_c = np.asarray(resp.outputs[0]), np.asarray(resp.outputs[1])
    dy = float(np.max(np.abs(y_c - rc.measurement_m[:n_c])))
    du = float(np.max(np.abs(u_c - rc.command_v[:n_c])))
    match = dy <= MATCH_LSB * lsb * (1 + 1e-9) and du <= MATCH_V
    rate_c = n_c / t_run
    print(
        f'loop: {steps} steps ({args.duration:g} s at 100 kHz), N = 10 play operators, '
        "the paper's UDE design at 1100 Hz"
    )
    print(f'{"engine":16s}{"wall s":>10s}{"steps/s":>14s}{"real-time x":>14s}')
    rows = (
        ('kernel alone', tk, steps),
        ('compiled', tc, steps),
        ('python', tp, steps),
        ('python-control', t_run, n_c),
    )
    for name, t, n in rows:
        print(f'{name:16s}{t:10.4f}{n / t:14.4g}{n / t * pm.sample_period_s:14.4g}')
    print(f'discretisation (plant.model() + discretise(), once per run): {td * 1e3:.2f} ms')
    print(
        'baseline python: the plain-Python Plant/UDEController steppers of the ROS nodes, '
        f'{steps} steps; identical outputs: {same}'
    )
    print(
        'baseline python-control: input_output_response of two discrete NonlinearIOSystem '
        f'blocks (plant with DAC, saturation, rate-dependent PI, c2d ZOH resonance, quantiser; '
        f'UDE difference equations), {n_c} steps scaled; trajectory vs ours: '
        f'max |dy| {dy * 1e9:.3g} nm (LSB {lsb * 1e9:g} nm), max |du| {du:.3g} V: '
        f'{"match" if match else "MISMATCH"}'
    )
    print(f'compiled / python speed ratio: {tp / tc:.1f}x')
    print(f'compiled / python-control speed ratio: {steps / tc / rate_c:.0f}x (goal >= 1000x)')
    print(
        f'real-time factor: kernel run_loop {steps / tk * pm.sample_period_s:.0f}x, simulate() '
        f'end to end {steps / tc * pm.sample_period_s:.0f}x (gate >= 300x)'
    )
    if not match:
        raise SystemExit('python-control trajectory does not match ours')


if __name__ == '__main__':
    main()
