"""Hypothesis settings of the property tests: repeatable and bounded in time.

``derandomize`` makes every run draw the same examples (CI is repeatable; a failure seen once is
seen again), no example database is written, and ``max_examples`` per property keeps the whole
directory well under a minute on the 2-core machine. ``HYPOTHESIS_PROFILE=thorough`` draws ten
times as many, randomly (a deeper search by hand; not in ``make test``).
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    'ci',
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    'thorough',
    derandomize=False,
    database=None,
    deadline=None,
    max_examples=600,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get('HYPOTHESIS_PROFILE', 'ci'))
