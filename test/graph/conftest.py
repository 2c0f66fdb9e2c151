"""Graph tests: loopback-only discovery; domains come from test/conftest.py (``domain_id``)."""

import os

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
