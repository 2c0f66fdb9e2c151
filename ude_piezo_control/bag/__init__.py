"""MCAP bags in rosbag2's format: write, read, recover; no rclpy needed.

Modules: `writer` (`BagWriter`, over mcap's Writer and rosbags' typesys), `reader` (`read_bag`),
`recover`, `fastread` (MCAP records walked by compiled code, for both), `cdr` (Float64 and Clock
payloads).
"""

from .errors import BagError
from .reader import BagContents, TopicData, read_bag
from .recover import RecoveryReport, recover
from .writer import BagWriter

__all__ = [
    'BagContents',
    'BagError',
    'BagWriter',
    'RecoveryReport',
    'TopicData',
    'read_bag',
    'recover',
]
