#!/usr/bin/env python3
"""The compiled loop of two checkouts, side by side: alternating runs, medians.

    .venv/bin/python bench/kernel_ab.py OLD_CHECKOUT NEW_CHECKOUT [--runs 8]

(e.g. ``git worktree add /tmp/old REV`` for OLD_CHECKOUT). Each run is a fresh process that
imports the package from that checkout's source tree, warms the numba cache, and times
``bench/sim_speed.py``'s kernel alone and ``simulate()`` end to end on 1 s of the default loop
(best of 9); the two checkouts alternate, so the drift of this machine's speed (+-30 % within
minutes) falls on both alike.
"""

import argparse
import statistics
import subprocess
import sys

RUN = """
import sys
sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[1] + '/bench')
import sim_speed as s
from ude_piezo_control.core.plant import preset
from ude_piezo_control.core.reference import Sine
from ude_piezo_control.core.ude import ControllerParameters
pm = preset('default').model()
cd = ControllerParameters(internal_model_frequency_hz=1100.0).discretise()
ref = Sine(1100.0)
s.simulate(pm, cd, ref, steps=100)
tc, r = s.best_time(lambda: s.simulate(pm, cd, ref, 1.0), 9)
tk = min(s.kernel_only(pm, cd, ref, r.steps) for _ in range(9))
print(1.0 / tk, 1.0 / tc)
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('old', help='checkout A (its source tree)')
    ap.add_argument('new', help='checkout B (its source tree)')
    ap.add_argument('--runs', type=int, default=8, help='runs of each (default 8)')
    args = ap.parse_args()
    got = {args.old: [], args.new: []}
    for _ in range(args.runs):
        for tree in (args.old, args.new):
            out = subprocess.run(
                [sys.executable, '-c', RUN, tree], capture_output=True, text=True, check=True
            )
            got[tree].append(tuple(float(x) for x in out.stdout.split()))
    for tree, rows in got.items():
        k = [r[0] for r in rows]
        c = [r[1] for r in rows]
        print(
            f'{tree}: kernel median {statistics.median(k):.0f}x ({min(k):.0f}-{max(k):.0f}), '
            f'simulate() median {statistics.median(c):.0f}x ({min(c):.0f}-{max(c):.0f}) real time'
        )


if __name__ == '__main__':
    main()
