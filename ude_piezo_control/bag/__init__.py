"""MCAP bags in rosbag2's format: write, read, recover; no rclpy needed.

Modules: `msgdefs` (schema texts, type hashes), `cdr` (Float64 and Clock payloads), `qos`
(``offered_qos_profiles``), `writer` (`BagWriter`), `reader` (`read_bag`), `recover`.
"""

from .errors import BagError
from .qos import Qos
from .reader import BagContents, TopicData, read_bag
from .recover import RecoveryReport, recover
from .writer import BagWriter

__all__ = [
    'BagContents',
    'BagError',
    'BagWriter',
    'Qos',
    'RecoveryReport',
    'TopicData',
    'read_bag',
    'recover',
]
