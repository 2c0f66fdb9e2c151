"""Schema texts and type hashes, against the Jazzy share files and rosbag2's layout."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from ude_piezo_control.bag import msgdefs

SHARE = Path(sys.prefix) / 'share'
TYPES = ['std_msgs/msg/Float64', 'rosgraph_msgs/msg/Clock', 'builtin_interfaces/msg/Time']


def test_float64_definition_is_the_msg_file() -> None:
    text = msgdefs.message_definition('std_msgs/msg/Float64')
    assert text == (SHARE / 'std_msgs/msg/Float64.msg').read_text()
    assert text.rstrip().endswith('float64 data')
    assert msgdefs.SEPARATOR not in text


def test_clock_definition_appends_time_after_separator() -> None:
    clock = (SHARE / 'rosgraph_msgs/msg/Clock.msg').read_text()
    time = (SHARE / 'builtin_interfaces/msg/Time.msg').read_text()
    text = msgdefs.message_definition('rosgraph_msgs/msg/Clock')
    assert text == clock + '\n' + '=' * 80 + '\nMSG: builtin_interfaces/Time\n' + time
    assert text.count('=' * 80) == 1


def test_short_type_name_is_accepted() -> None:
    assert msgdefs.message_definition('std_msgs/Float64') == msgdefs.message_definition(
        'std_msgs/msg/Float64'
    )


@pytest.mark.parametrize('type_name', TYPES)
def test_fallback_table_equals_share_files(
    type_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from_files = msgdefs.message_definition(type_name)
    hash_from_files = msgdefs.type_hash(type_name)
    monkeypatch.setattr(msgdefs, '_share_dirs', lambda: [])
    assert msgdefs.message_definition(type_name) == from_files
    assert msgdefs.type_hash(type_name) == hash_from_files


def test_type_hashes_are_the_json_values() -> None:
    assert (
        msgdefs.type_hash('std_msgs/msg/Float64')
        == 'RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a'
    )
    assert (
        msgdefs.type_hash('rosgraph_msgs/msg/Clock')
        == 'RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564'
    )
    assert (
        msgdefs.type_hash('builtin_interfaces/msg/Time')
        == 'RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197'
    )


def test_unknown_type_raises_and_has_no_hash(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(msgdefs, '_share_dirs', lambda: [])
    with pytest.raises(msgdefs.MessageDefinitionError, match='no_such_msgs/msg/Thing'):
        msgdefs.message_definition('no_such_msgs/msg/Thing')
    assert msgdefs.type_hash('no_such_msgs/msg/Thing') == ''
    with pytest.raises(msgdefs.MessageDefinitionError):
        msgdefs.split_type_name('not a type')
