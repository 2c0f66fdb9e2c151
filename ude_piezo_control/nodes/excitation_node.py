"""``excitation_source``: publishes an open-loop excitation on ``voltage`` (std_msgs/Float64, V).

It stands where the controller stands, for identification runs (``ude-piezo excite``): the
stage is driven by u(t) of `~ude_piezo_control.core.excitation` and records its response.
Lockstep: for every /clock tick t_k = k T_s it publishes u_k = u(k T_s), evaluated in blocks of
samples (so a recorded run can be reproduced sample for sample offline); a tick that is not one
sample after the previous one stops it with an error. Wall-clock (an outside stage driver):
a timer at 1 / T_s publishes u(t - t_0). The command stays within the amplifier's input limits
(``input_voltage_min_v``/``input_voltage_max_v``, the ``/**`` section the plant reads), which
``ExcitationParameters`` checks at start and for every run-time change.
"""

from __future__ import annotations

import sys
from typing import Any

from std_msgs.msg import Float64

from ..core.errors import ParameterError
from ..core.excitation import ExcitationParameters
from .common import (
    GatedPublisher,
    check_overrides,
    declare_common,
    declare_component,
    declare_min_subscribers,
    loop_qos,
    min_subscribers_parameter,
    parameters_help,
    run_node,
    set_parameters_result,
    validated_change,
)
from .signal_source import SignalSource

NODE_NAME = 'excitation_source'

PARAMETERS = (min_subscribers_parameter(what='voltage'),)


class ExcitationNode(SignalSource):
    """The excitation source; see the module docstring."""

    signal_name = 'excitation'

    def __init__(self, node_name: str = NODE_NAME, **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self.options = declare_common(self)
        self.params: ExcitationParameters = declare_component(self, ExcitationParameters)
        qos = loop_qos(self.options.qos_reliability)
        pub = GatedPublisher(
            self, Float64, 'voltage', qos, declare_min_subscribers(self, what='voltage')
        )
        self.start_signal(
            self.params.build(),
            self.params.sample_period_s,
            pub,
            self.options.mode == 'lockstep',
            qos,
        )
        self.add_on_set_parameters_callback(self._on_set_parameters)
        check_overrides(self, ('use_sim_time',))

    def _on_set_parameters(self, params: list[Any]) -> Any:
        try:
            new = validated_change(self.params, params)
            sig = new.build() if new is not self.params else self.signal
        except (ParameterError, ValueError) as exc:
            return set_parameters_result(False, str(exc))
        self.params = new
        self.set_signal(sig)  # the next sample is computed from the new signal
        return set_parameters_result(True)

    def final_report(self) -> None:
        text = f'{self.get_name()}: {self.published} commands published'
        if self.errors:
            text += f'; error: {self.errors[0]}'
        sys.stderr.write(text + '\n')


def make_node(node_name: str = NODE_NAME, **node_kwargs: Any) -> ExcitationNode:
    """Create the excitation node."""
    return ExcitationNode(node_name, **node_kwargs)


HELP_PARAMETERS = parameters_help((ExcitationParameters,), PARAMETERS)


def main(argv: list[str] | None = None) -> int:
    """Executable ``excitation_node``."""
    return run_node(make_node, argv, __doc__ or '', HELP_PARAMETERS)


if __name__ == '__main__':
    sys.exit(main())
