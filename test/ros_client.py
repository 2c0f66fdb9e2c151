"""Test helpers that are not our node classes: a plain rclpy client of the controller node and
the CLI as a subprocess (importable from every test dir: test/conftest.py puts test/ on the
path).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from typing import Any


class PlainClient:
    """A plain rclpy node that plays plant and reference for a controller node in lockstep.

    It publishes ``reference`` and ``displacement`` and subscribes ``voltage`` (reliable, keep
    last 100); ``ctrl`` and the client spin on one SingleThreadedExecutor. ``timeout_s`` is
    the whole exchange's, from construction: matching and every command. :meth:`close`
    shuts the executor down first, then destroys both nodes.
    """

    def __init__(self, context: Any, ctrl: Any, name: str, timeout_s: float = 20.0) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64

        self._msg = Float64
        self.ctrl = ctrl
        self.node = rclpy.create_node(name, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.deadline = time.monotonic() + timeout_s
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=100,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        self.pub_r = self.node.create_publisher(Float64, 'reference', qos)
        self.pub_y = self.node.create_publisher(Float64, 'displacement', qos)
        #: Every command received, in order.
        self.got: list[float] = []
        self.node.create_subscription(Float64, 'voltage', lambda m: self.got.append(m.data), qos)
        self.executor.add_node(ctrl)
        self.executor.add_node(self.node)

    def match(self) -> None:
        """Spin until the controller hears both inputs and the client hears its command."""
        while (
            self.pub_r.get_subscription_count() < 1
            or self.pub_y.get_subscription_count() < 1
            or self.ctrl.pub_u.subscription_count() < 1
        ):
            self.executor.spin_once(timeout_sec=0.05)
            assert time.monotonic() < self.deadline, 'the client and the node did not match'

    def command(self, reference_m: float, measurement_m: float) -> float:
        """Send one sample's r and y, spin until its command arrives, return it."""
        k = len(self.got)
        self.pub_r.publish(self._msg(data=float(reference_m)))
        self.pub_y.publish(self._msg(data=float(measurement_m)))
        while len(self.got) <= k:
            self.executor.spin_once(timeout_sec=0.05)
            assert time.monotonic() < self.deadline, f'no command for sample {k}'
        return self.got[k]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctrl.destroy_node()


def cli(*args: str, domain_id: int, timeout_s: float = 120.0) -> tuple[Any, str]:
    """``ude-piezo ARGS`` in the test's domain: (its JSON output, its stderr); exit 0 asserted."""
    exe = shutil.which('ude-piezo')
    cmd = [exe] if exe else [sys.executable, '-m', 'ude_piezo_control.cli']
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id))
    run = subprocess.run(
        cmd + list(args), capture_output=True, text=True, timeout=timeout_s, env=env
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout), run.stderr
