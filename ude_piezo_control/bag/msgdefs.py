"""Message definitions (``ros2msg`` schema text) and RIHS01 type hashes, as rosbag2 stores them.

The schema of an MCAP channel written by rosbag2 holds the ``.msg`` text of the type, followed by
the text of every message type it depends on (depth first, each dependency once), each preceded
by a line of 80 ``=`` and a line ``MSG: <type as written in the field>``.  The texts are read
from the ament share directories (``<prefix>/share/<pkg>/msg/<Name>.msg``); a small built-in
table covers the types this package records, so the bag layer works without ROS installed.
"""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

__all__ = [
    'MessageDefinitionError',
    'SEPARATOR',
    'message_definition',
    'split_type_name',
    'type_hash',
]

SEPARATOR = '=' * 80

_PRIMITIVES = frozenset(
    {
        'bool',
        'byte',
        'char',
        'float32',
        'float64',
        'int8',
        'uint8',
        'int16',
        'uint16',
        'int32',
        'uint32',
        'int64',
        'uint64',
        'string',
        'wstring',
    }
)

_NAME = '[A-Za-z][A-Za-z0-9_]*'
_TYPE_RE = re.compile(rf'^({_NAME})/(?:({_NAME})/)?({_NAME})$')

# Verbatim copies of the Jazzy share files, so that a bag written without ROS installed carries
# the same schema text and hash as one written by rosbag2 (checked against the files in tests).
_FALLBACK_MSG: dict[str, str] = {
    'std_msgs/msg/Float64': (
        '# This was originally provided as an example message.\n'
        '# It is deprecated as of Foxy\n'
        '# It is recommended to create your own semantically meaningful message.\n'
        '# However if you would like to continue using this please use the equivalent in'
        ' example_msgs.\n'
        '\n'
        'float64 data\n'
    ),
    'rosgraph_msgs/msg/Clock': (
        '# This message communicates the current time.\n'
        '#\n'
        '# For more information, see https://design.ros2.org/articles/clock_and_time.html.\n'
        'builtin_interfaces/Time clock\n'
    ),
    'builtin_interfaces/msg/Time': (
        '# This message communicates ROS Time defined here:\n'
        '# https://design.ros2.org/articles/clock_and_time.html\n'
        '\n'
        '# The seconds component, valid over all int32 values.\n'
        'int32 sec\n'
        '\n'
        '# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds'
        ' component. \n'
        '# e.g.\n'
        '# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}\n'
        '# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}\n'
        'uint32 nanosec\n'
    ),
}

_FALLBACK_HASH: dict[str, str] = {
    'std_msgs/msg/Float64': 'RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a',  # noqa: E501
    'rosgraph_msgs/msg/Clock': 'RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564',  # noqa: E501
    'builtin_interfaces/msg/Time': 'RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197',  # noqa: E501
}


class MessageDefinitionError(LookupError):
    """The definition or hash of a message type could not be found or understood."""


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Name`` (or ``pkg/Name``) into package, namespace and name.

    Parameters
    ----------
    type_name : str
        Full (``std_msgs/msg/Float64``) or short (``std_msgs/Float64``) type name.

    Returns
    -------
    tuple of str
        ``(package, namespace, name)``; the namespace defaults to ``msg``.

    Raises
    ------
    MessageDefinitionError
        If the name is not of one of the two forms.
    """
    match = _TYPE_RE.match(type_name)
    if match is None:
        raise MessageDefinitionError(
            f'type name {type_name!r} is not of the form pkg/msg/Name or pkg/Name'
        )
    package, namespace, name = match.groups()
    return package, namespace or 'msg', name


def _full_name(type_name: str) -> str:
    package, namespace, name = split_type_name(type_name)
    return f'{package}/{namespace}/{name}'


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    # The PyPI ROS wheels install their share files into the interpreter prefix, which is not
    # on AMENT_PREFIX_PATH unless a Makefile or a setup script put it there.
    prefixes.append(sys.prefix)
    seen: list[Path] = []
    for prefix in prefixes:
        share = Path(prefix) / 'share'
        if share not in seen:
            seen.append(share)
    return seen


def _find_share_file(type_name: str, suffix: str) -> Path | None:
    package, namespace, name = split_type_name(type_name)
    for share in _share_dirs():
        candidate = share / package / namespace / f'{name}{suffix}'
        if candidate.is_file():
            return candidate
    return None


def _msg_text(type_name: str) -> str:
    full = _full_name(type_name)
    path = _find_share_file(full, '.msg')
    if path is not None:
        return path.read_text(encoding='utf-8')
    try:
        return _FALLBACK_MSG[full]
    except KeyError:
        raise MessageDefinitionError(
            f'no .msg definition of {full} in the ament share directories '
            f'({", ".join(str(s) for s in _share_dirs())}) and none built in'
        ) from None


def _dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a ``.msg`` text, as written, sorted as rosbag2 sorts them."""
    found: set[str] = set()
    for raw in text.splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]
        # Constants ("int32 X=1") have primitive types; bounded strings read "string<=5".
        field_type = field_type.split('[', 1)[0].split('<', 1)[0]
        if field_type in _PRIMITIVES:
            continue
        found.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(found)


def message_definition(type_name: str) -> str:
    """Complete ``ros2msg`` definition of a message type, with its dependencies appended.

    Parameters
    ----------
    type_name : str
        Type such as ``std_msgs/msg/Float64`` or ``rosgraph_msgs/msg/Clock``.

    Returns
    -------
    str
        The schema data rosbag2 writes for a channel of this type.

    Raises
    ------
    MessageDefinitionError
        If the type (or one of its dependencies) has no ``.msg`` file and is not built in.

    Notes
    -----
    The layout is that of rosbag2's local message definition source: the root text first; then,
    for each dependency of a text in sorted order and only the first time it is met,
    ``'\\n' + 80 * '=' + '\\nMSG: ' + dep + '\\n'`` followed by the dependency's own (recursively
    expanded) text.  ``dep`` is the type as spelt in the field, e.g. ``builtin_interfaces/Time``.
    """
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth > 50:
            raise MessageDefinitionError(f'dependencies of {type_name} nest too deep')
        package = split_type_name(name)[0]
        text = _msg_text(name)
        parts = [text]
        for dep in _dependencies(text, package):
            key = _full_name(dep)
            if key in seen:
                continue
            seen.add(key)
            parts.append(f'\n{SEPARATOR}\nMSG: {dep}\n')
            parts.append(expand(dep, depth + 1))
        return ''.join(parts)

    return expand(type_name, 0)


def type_hash(type_name: str) -> str:
    """RIHS01 type description hash of a message type (``topic_type_hash`` in rosbag2 bags).

    Parameters
    ----------
    type_name : str
        Type such as ``std_msgs/msg/Float64``.

    Returns
    -------
    str
        ``RIHS01_`` followed by 64 hex digits, read from the share directory's ``.json`` type
        description, else taken from the built-in table; ``''`` if neither knows the type
        (rosbag2 then also leaves the hash empty).
    """
    full = _full_name(type_name)
    path = _find_share_file(full, '.json')
    if path is not None:
        try:
            description = json.loads(path.read_text(encoding='utf-8'))
            for entry in description.get('type_hashes', []):
                if entry.get('type_name') == full:
                    return str(entry['hash_string'])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            pass
    return _FALLBACK_HASH.get(full, '')
