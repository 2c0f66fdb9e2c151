"""The loop's topics as the graph publishes and the recorder writes them (one source for all).

Pure data: imported by the nodes, the graph runners and the offline bag analysis alike.
"""

#: Topic (as seen from the root namespace) -> message type, in the recorder's order.
LOOP_TOPIC_TYPES: tuple[tuple[str, str], ...] = (
    ('/clock', 'rosgraph_msgs/msg/Clock'),
    ('/reference', 'std_msgs/msg/Float64'),
    ('/displacement', 'std_msgs/msg/Float64'),
    ('/voltage', 'std_msgs/msg/Float64'),
    ('/ude_controller/reference_model', 'std_msgs/msg/Float64'),
    ('/ude_controller/tracking_error', 'std_msgs/msg/Float64'),
    ('/ude_controller/disturbance_estimate', 'std_msgs/msg/Float64'),
)

#: Signal name (as in SimulationResult) -> the Float64 topic that carries it.
SIGNAL_TOPICS: dict[str, str] = {
    'reference_m': '/reference',
    'measurement_m': '/displacement',
    'command_v': '/voltage',
    'reference_model_m': '/ude_controller/reference_model',
    'tracking_error_m': '/ude_controller/tracking_error',
    'disturbance_estimate': '/ude_controller/disturbance_estimate',
}
