#!/usr/bin/env python3
"""Deadline misses of the wall-clock mode against the sample rate, on this machine.

All three nodes in one process on one EventsExecutor (the default of ``ude-piezo experiment
--mode wallclock``). A deadline miss is a sample taken before the command computed from the
previous sample arrived. Prints, per rate, the fraction of missed samples and the achieved
sample rate, and the highest rate with fewer than 0.1 % misses.
"""

import argparse
import os

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

from ude_piezo_control.config import build_config  # noqa: E402
from ude_piezo_control.nodes.graph import run_graph  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        '--rates',
        type=float,
        nargs='+',
        default=[250, 500, 1000, 1250, 2000, 2500, 4000, 5000],
        help='sample rates to try, Hz',
    )
    ap.add_argument('--seconds', type=float, default=2.0, help='wall time per rate')
    ap.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 61)))
    args = ap.parse_args()
    print(f'{"rate Hz":>9s}{"samples":>9s}{"misses":>8s}{"miss %":>9s}{"achieved Hz":>13s}')
    best = None
    for rate in args.rates:
        ts = 1.0 / rate
        # The paper's gains need 100 kHz (k T_s = 2); at these rates they are unstable, so the
        # controller is detuned (100x smaller gain through b) to keep the loop quiet: the
        # timing, not the tracking, is measured here.
        cfg = build_config(
            overrides=[f'{c}.sample_period_s={ts}' for c in ('plant', 'controller', 'reference')]
            + [
                f'controller.error_gain_per_s={0.2 * rate}',
                f'design_model.first_order_pole_rad_s={0.1 * rate}',
                'design_model.first_order_gain_m_per_v_s=80.0',
                'controller.internal_model_harmonics=[]',
                'controller.internal_model_alpha_rad_s=[]',
                'controller.internal_model_beta_rad2_s2=[]',
                f'controller.filter_alpha_rad_s={0.05 * rate}',
            ]
        )
        run = run_graph(cfg, args.seconds, mode='wallclock', domain_id=args.domain_id)
        frac = run.deadline_misses / run.steps
        print(
            f'{rate:9.0f}{run.steps:9d}{run.deadline_misses:8d}{100 * frac:9.3f}'
            f'{run.steps / run.wall_s:13.0f}'
        )
        if frac < 1e-3:
            best = rate
    print(
        f'highest rate with < 0.1 % misses: {best} Hz'
        if best
        else 'no rate tried had < 0.1 % misses'
    )


if __name__ == '__main__':
    main()
