"""The loop's topics as the graph publishes and the recorder writes them (one source for all).

Pure data: imported by the nodes, the graph runners and the offline bag analysis alike.

The controller's diagnostics (y_m, e = y_m - y, the disturbance estimate) come either one
message per sample on three Float64 topics (``per_sample``: what a live plot or a wall-clock
analysis wants) or ``batched``: one ``std_msgs/Float64MultiArray`` on `DIAGNOSTICS_TOPIC` per
block of samples, each row holding the controller's sample index and the three values (see
`ude_piezo_control.diagnostics`). Lockstep runs batch them: three publications per sample
would cost the loop as much as the loop's own four (``bench/ros_loop.py``).
"""

#: The loop itself: what each sample needs, and nothing else.
CORE_TOPIC_TYPES: tuple[tuple[str, str], ...] = (
    ('/clock', 'rosgraph_msgs/msg/Clock'),
    ('/reference', 'std_msgs/msg/Float64'),
    ('/displacement', 'std_msgs/msg/Float64'),
    ('/voltage', 'std_msgs/msg/Float64'),
)

#: An identification run: the excitation stands where the controller stands (no reference).
EXCITATION_TOPIC_TYPES: tuple[tuple[str, str], ...] = (
    ('/clock', 'rosgraph_msgs/msg/Clock'),
    ('/voltage', 'std_msgs/msg/Float64'),
    ('/displacement', 'std_msgs/msg/Float64'),
)

#: The controller's diagnostics, one Float64 message per sample each.
PER_SAMPLE_DIAGNOSTICS: tuple[tuple[str, str], ...] = (
    ('/ude_controller/reference_model', 'std_msgs/msg/Float64'),
    ('/ude_controller/tracking_error', 'std_msgs/msg/Float64'),
    ('/ude_controller/disturbance_estimate', 'std_msgs/msg/Float64'),
)

#: The controller's diagnostics in blocks of samples.
DIAGNOSTICS_TOPIC = '/ude_controller/diagnostics'
DIAGNOSTICS_TYPE = 'std_msgs/msg/Float64MultiArray'

#: Ways the controller publishes its diagnostics (``auto``: batched in lockstep, else per sample).
DIAGNOSTICS_MODES = ('auto', 'per_sample', 'batched', 'off')

#: Every topic a recorder of the loop may see, in the recorder's order.
LOOP_TOPIC_TYPES: tuple[tuple[str, str], ...] = (
    *CORE_TOPIC_TYPES,
    *PER_SAMPLE_DIAGNOSTICS,
    (DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE),
)

#: Signal name (as in SimulationResult) -> the Float64 topic that carries it per sample.
SIGNAL_TOPICS: dict[str, str] = {
    'reference_m': '/reference',
    'measurement_m': '/displacement',
    'command_v': '/voltage',
    'reference_model_m': '/ude_controller/reference_model',
    'tracking_error_m': '/ude_controller/tracking_error',
    'disturbance_estimate': '/ude_controller/disturbance_estimate',
}


def diagnostics_mode(requested: str, mode: str) -> str:
    """The diagnostics mode a controller in ``mode`` ('lockstep'/'wallclock') uses."""
    if requested not in DIAGNOSTICS_MODES:
        raise ValueError(
            f'diagnostics = {requested!r}: must be one of {", ".join(DIAGNOSTICS_MODES)}'
        )
    if requested == 'auto':
        return 'batched' if mode == 'lockstep' else 'per_sample'
    return requested


def loop_topics(diagnostics: str) -> tuple[tuple[str, str], ...]:
    """The topics a run whose controller uses ``diagnostics`` (not 'auto') publishes."""
    extra = {
        'per_sample': PER_SAMPLE_DIAGNOSTICS,
        'batched': ((DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE),),
        'off': (),
    }[diagnostics]
    return (*CORE_TOPIC_TYPES, *extra)
