#!/usr/bin/env python3
"""Real-time factor of the compiled kernel and of the plain-Python steppers, side by side.

The same loop for both: 1 s of simulated time at 100 kHz (T_s = 10 us), the default P-753
plant with N = 10 play operators, the paper's controller at 1100 Hz. The kernel is compiled
(and its cache warmed) before timing; each engine is timed as the best of several repeats.
"""

import argparse
import time

import numpy as np

from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.simulate import simulate
from ude_piezo_control.core.ude import ControllerParameters


def best_time(engine, plant, ctrl, ref, duration, repeats):
    times = []
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = simulate(plant, ctrl, ref, duration, engine=engine)
        times.append(time.perf_counter() - t0)
    return min(times), result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=1.0, help='simulated seconds (default 1)')
    ap.add_argument('--repeats', type=int, default=3, help='repeats per engine (default 3)')
    args = ap.parse_args()
    plant = preset('default')
    assert plant.hysteresis().operators == 10
    ctrl = ControllerParameters(internal_model_frequency_hz=1100.0)
    ref = Sine(1100.0)
    simulate(plant, ctrl, ref, steps=100)  # compile / load the cache
    tc, rc = best_time('compiled', plant, ctrl, ref, args.duration, args.repeats)
    tp, rp = best_time('python', plant, ctrl, ref, args.duration, max(1, args.repeats - 2))
    same = np.array_equal(rc.measurement_m, rp.measurement_m)
    steps = rc.steps
    print(f'loop: {steps} steps ({args.duration:g} s at 100 kHz), N = 10 play operators')
    print(f'{"engine":10s}{"wall s":>10s}{"steps/s":>14s}{"real-time x":>14s}')
    for name, t in (('compiled', tc), ('python', tp)):
        print(f'{name:10s}{t:10.4f}{steps / t:14.4g}{args.duration / t:14.2f}')
    print(f'compiled / python speed ratio: {tp / tc:.1f}x; identical outputs: {same}')


if __name__ == '__main__':
    main()
