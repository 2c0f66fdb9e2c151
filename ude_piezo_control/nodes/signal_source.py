"""A node that publishes a known signal of time s(t) on one topic: the reference generator
(``reference``, m) and the excitation source (``voltage``, V).

Lockstep: for every /clock tick t_k = k T_s it publishes s_k = s(k T_s), evaluated in blocks
of samples exactly as the offline loop evaluates them (:class:`~ude_piezo_control.core.
reference.SignalSamples`); a tick that is not one sample after the previous one stops it with
an error (a mismatched loop is never run silently). Wall-clock: a timer at 1 / T_s publishes
s(t - t_0).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from ..core.reference import SignalSamples
from .common import ClockTicks, clock_ns, period_ns

BLOCK = 1024


class SignalSource(Node):
    """Base of the signal nodes; a subclass calls :meth:`start_signal` from its constructor."""

    #: What the signal is, in error messages ('reference', 'excitation').
    signal_name = 'signal'

    def start_signal(
        self,
        signal: Callable[[Any], Any],
        sample_period_s: float,
        publisher: Any,
        lockstep: bool,
        qos: Any,
        *,
        clock_events: Any = None,
        on_block: Callable[[Any], None] | None = None,
        publish_first: bool = False,
    ) -> None:
        """Publish ``signal`` through ``publisher`` per /clock tick (``lockstep``) or timer.

        ``clock_events``: event callbacks of the /clock subscription; ``on_block``: sees the
        times of each block computed; ``publish_first``: wall clock, publish s(0) at once.
        """
        self.sample_period_s = sample_period_s
        self.pub = publisher
        self.published = 0
        self.errors: list[str] = []
        self.finished = False
        self.exit_code = 0
        self.ticks = ClockTicks(period_ns(sample_period_s))
        self._on_block = on_block
        self._msg = Float64()
        self.set_signal(signal)
        if lockstep:
            self.sub = self.create_subscription(
                Clock,
                '/clock',
                self._on_clock,
                qos,
                event_callbacks=clock_events,
                raw=True,  # the serialized Clock: read by clock_ns (nodes.common)
            )
        else:
            self._t0: int | None = None
            self._timer = self.create_timer(sample_period_s, self._on_tick)
            if publish_first:
                self._on_tick()

    def set_signal(self, signal: Callable[[Any], Any]) -> None:
        """Publish ``signal`` from the next sample on."""
        self.signal = signal
        self.samples = SignalSamples(signal, self.sample_period_s, BLOCK, on_block=self._on_block)

    def value_at(self, k: int) -> float:
        """s_k = s(k T_s), computed in blocks exactly as ``simulate`` does."""
        return self.samples.value_at(k)

    def _on_clock(self, msg: bytes) -> None:
        if self.finished:
            return
        try:
            k = self.ticks.next(clock_ns(msg))
        except ValueError as exc:
            self.fail(
                f'{exc}: the plant and the {self.signal_name} disagree on the sample period, '
                'or a tick was lost'
            )
            return
        if k is None:
            return  # the plant ticked again after a stall: answered
        self._msg.data = self.value_at(k)
        self.pub.publish(self._msg)
        self.published += 1

    def stop(self) -> None:
        """Publish nothing more (wall clock: the timer is cancelled)."""
        self.finished = True
        timer = getattr(self, '_timer', None)
        if timer is not None:
            timer.cancel()

    def _on_tick(self) -> None:
        if self.finished:
            return
        now = self.get_clock().now().nanoseconds
        if self._t0 is None:
            self._t0 = now
        self._msg.data = float(self.signal(np.float64((now - self._t0) * 1e-9)))
        self.pub.publish(self._msg)
        self.published += 1

    def report_error(self, reason: str) -> None:
        """Where an error goes (the log; a subclass with a fault topic reports it there)."""
        self.get_logger().error(reason)

    def fail(self, reason: str) -> None:
        """Stop publishing, exit status 1 with ``reason``."""
        self.errors.append(reason)
        self.report_error(reason)
        self.finished = True
        self.exit_code = 1
        on_finished = getattr(self, 'on_finished', None)
        if on_finished is not None:
            on_finished()  # the executable ends with status 1 and the reason in its log
