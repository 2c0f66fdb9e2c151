"""QoS profiles as rosbag2 (metadata version 9, Jazzy) serialises them in ``offered_qos_profiles``.

The string is a YAML sequence with one mapping per offered profile, in the block style of
yaml-cpp, policies spelt as lower-case names (``keep_last``, ``reliable``, ...) and durations as
``{sec, nsec}``; an infinite duration is ``sec: 9223372036, nsec: 854775807`` (2**63 - 1 ns).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    'DURABILITIES',
    'HISTORIES',
    'INFINITE_NS',
    'LIVELINESSES',
    'Qos',
    'RELIABILITIES',
    'serialize_qos_profiles',
]

INFINITE_NS = 2**63 - 1

HISTORIES = ('system_default', 'keep_last', 'keep_all', 'unknown')
RELIABILITIES = ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available')
DURABILITIES = ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available')
LIVELINESSES = (
    'system_default',
    'automatic',
    'manual_by_node',
    'manual_by_topic',
    'unknown',
    'best_available',
)


@dataclass(frozen=True)
class Qos:
    """One offered QoS profile of a recorded topic.

    Parameters
    ----------
    history : str
        One of `HISTORIES`.
    depth : int
        History depth, >= 0.
    reliability : str
        One of `RELIABILITIES`.
    durability : str
        One of `DURABILITIES`.
    deadline_ns, lifespan_ns, liveliness_lease_duration_ns : int
        Durations in nanoseconds; `INFINITE_NS` (the default) means none.
    liveliness : str
        One of `LIVELINESSES`.
    avoid_ros_namespace_conventions : bool
        The rmw flag of the same name.

    Notes
    -----
    The defaults are rclpy's ``QoSProfile(depth=10)`` as a publisher offers it: keep last 10,
    reliable, volatile, automatic liveliness, no deadline, lifespan or lease duration.
    """

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline_ns: int = INFINITE_NS
    lifespan_ns: int = INFINITE_NS
    liveliness: str = 'automatic'
    liveliness_lease_duration_ns: int = INFINITE_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for field, value, allowed in (
            ('history', self.history, HISTORIES),
            ('reliability', self.reliability, RELIABILITIES),
            ('durability', self.durability, DURABILITIES),
            ('liveliness', self.liveliness, LIVELINESSES),
        ):
            if value not in allowed:
                raise ValueError(f'Qos.{field} = {value!r}: must be one of {", ".join(allowed)}')
        if self.depth < 0:
            raise ValueError(f'Qos.depth = {self.depth!r}: must be >= 0')
        for field, ns in (
            ('deadline_ns', self.deadline_ns),
            ('lifespan_ns', self.lifespan_ns),
            ('liveliness_lease_duration_ns', self.liveliness_lease_duration_ns),
        ):
            if not 0 <= ns <= INFINITE_NS:
                raise ValueError(f'Qos.{field} = {ns!r}: must be in [0, {INFINITE_NS}]')

    def to_yaml(self) -> str:
        """This profile as one item of rosbag2's ``offered_qos_profiles`` sequence.

        Returns
        -------
        str
            The item, without a trailing newline.
        """

        def duration(name: str, ns: int) -> str:
            sec, nsec = divmod(ns, 1_000_000_000)
            return f'  {name}:\n    sec: {sec}\n    nsec: {nsec}'

        return '\n'.join(
            (
                f'- history: {self.history}',
                f'  depth: {self.depth}',
                f'  reliability: {self.reliability}',
                f'  durability: {self.durability}',
                duration('deadline', self.deadline_ns),
                duration('lifespan', self.lifespan_ns),
                f'  liveliness: {self.liveliness}',
                duration('liveliness_lease_duration', self.liveliness_lease_duration_ns),
                '  avoid_ros_namespace_conventions: '
                + ('true' if self.avoid_ros_namespace_conventions else 'false'),
            )
        )


def serialize_qos_profiles(profiles: Qos | list[Qos] | tuple[Qos, ...]) -> str:
    """The ``offered_qos_profiles`` string for one or more profiles.

    Parameters
    ----------
    profiles : Qos or sequence of Qos
        The offered profiles (one per publisher).

    Returns
    -------
    str
        The YAML text, the same in the channel metadata and in ``metadata.yaml``.
    """
    items = [profiles] if isinstance(profiles, Qos) else list(profiles)
    return '\n'.join(p.to_yaml() for p in items)
