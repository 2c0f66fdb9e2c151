"""The controller's batched diagnostics: one ``std_msgs/Float64MultiArray`` per block of samples.

Layout of each message on ``/ude_controller/diagnostics`` (`topics.DIAGNOSTICS_TOPIC`):

- ``layout.dim[0]``: label ``sample``, size n (samples in this message), stride 4 n;
- ``layout.dim[1]``: label ``sample_index,reference_model_m,tracking_error_m,disturbance_estimate``
  (`ROW_LABEL`), size 4, stride 4;
- ``data``: n rows of four values, sample after sample: the controller's sample index k (the
  k-th command it published, from 0; exact as a float64 up to 2^53), y_m in m, e = y_m - y in m
  and the disturbance estimate in m/s. NaN rows are samples answered while tripped.

The node side (`DiagnosticsBatcher`) appends four floats per sample and publishes a block when
it is full, when the loop has been idle for a while (the end of a lockstep run) and at shutdown.
The reading side (`decode_batches`) uses rosbags' CDR deserializer, not ours.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np
from numpy.typing import NDArray

#: The names of the four values of a row, in order.
ROW_FIELDS = ('sample_index', 'reference_model_m', 'tracking_error_m', 'disturbance_estimate')
ROW_LABEL = ','.join(ROW_FIELDS)
#: Default samples per message (10 ms at 100 kHz; 32 kB of data).
DEFAULT_BATCH_SAMPLES = 1000


class DiagnosticsBatcher:
    """Collects the diagnostics of each sample and publishes them in blocks (node side).

    Parameters
    ----------
    publish : callable
        Publishes one ``Float64MultiArray``.
    msg_type, dim_type : type
        ``std_msgs.msg.Float64MultiArray`` and ``std_msgs.msg.MultiArrayDimension``.
    batch_samples : int
        Samples per message (>= 1).
    """

    def __init__(self, publish: Any, msg_type: Any, dim_type: Any, batch_samples: int) -> None:
        if not isinstance(batch_samples, int) or batch_samples < 1:
            raise ValueError(f'diagnostics_batch_samples = {batch_samples!r}: must be >= 1')
        self._publish = publish
        self._msg_type = msg_type
        self._dim_type = dim_type
        self._limit = 4 * batch_samples
        self._buf: list[float] = []
        self.published_samples = 0
        self.messages = 0

    @property
    def pending(self) -> int:
        """Samples collected but not yet published."""
        return len(self._buf) // 4

    def add(self, k: int, reference_model: float, error: float, estimate: float) -> None:
        """One sample's row; publishes the block once it is full."""
        buf = self._buf
        buf.extend((k, reference_model, error, estimate))
        if len(buf) >= self._limit:
            self.flush()

    def flush(self) -> None:
        """Publish what has been collected (nothing if empty)."""
        buf = self._buf
        if not buf:
            return
        n = len(buf) // 4
        msg = self._msg_type()
        msg.layout.dim = [
            self._dim_type(label='sample', size=n, stride=4 * n),
            self._dim_type(label=ROW_LABEL, size=4, stride=4),
        ]
        msg.data = array('d', buf)
        self._buf = []
        self._publish(msg)
        self.published_samples += n
        self.messages += 1


@dataclass
class Diagnostics:
    """Batched diagnostics unpacked into one array per value, ordered by sample index."""

    sample_index: NDArray[np.int64]
    reference_model_m: NDArray[np.float64]
    tracking_error_m: NDArray[np.float64]
    disturbance_estimate: NDArray[np.float64]
    warnings: list[str] = field(default_factory=list)

    @property
    def samples(self) -> int:
        """Rows held (samples 0 .. samples - 1)."""
        return int(self.sample_index.size)


_TYPESTORE: Any = None


def _deserialize(payload: bytes) -> Any:
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE.deserialize_cdr(payload, 'std_msgs/msg/Float64MultiArray')


def rows_in(payload: bytes) -> int:
    """Samples in one diagnostics message (its rows; ValueError if not one of ours)."""
    return int(decode_block(payload).shape[0])


def decode_block(payload: bytes, i: int = 0) -> NDArray[np.float64]:
    """The rows (n x 4) of one diagnostics message (``i``: its number, for the error).

    Raises
    ------
    ValueError
        Not CDR of Float64MultiArray, or not the layout above.
    """
    try:
        msg = _deserialize(bytes(payload))
    except Exception as exc:  # rosbags raises several types for malformed CDR
        raise ValueError(f'diagnostics message {i}: not a Float64MultiArray ({exc})') from None
    dims = msg.layout.dim
    data = np.asarray(msg.data, dtype=np.float64)
    if (
        len(dims) != 2
        or dims[0].label != 'sample'
        or dims[1].label != ROW_LABEL
        or dims[1].size != 4
        or data.size != 4 * dims[0].size
    ):
        labels = [d.label for d in dims]
        raise ValueError(
            f'diagnostics message {i}: layout {labels} with {data.size} values is not '
            f'[sample, {ROW_LABEL}] (n x 4)'
        )
    return data.reshape(-1, 4)


def decode_batches(payloads: Iterable[bytes]) -> Diagnostics:
    """Unpack the CDR payloads of the diagnostics topic, in the order they were published.

    The rows must be samples 0, 1, 2, ... in order; at the first gap or repeat the rest is left
    out and ``warnings`` says where (a lost message would otherwise shift every later sample).

    Raises
    ------
    ValueError
        A payload that is not CDR of Float64MultiArray, or whose layout is not the one above.
    """
    blocks = [decode_block(payload, i) for i, payload in enumerate(payloads)]
    rows = np.concatenate(blocks) if blocks else np.zeros((0, 4))
    index = rows[:, 0]
    warnings = []
    expected = np.arange(index.size, dtype=np.float64)
    bad = np.flatnonzero(index != expected)
    n = int(bad[0]) if bad.size else index.size
    if bad.size:
        warnings.append(
            f'diagnostics: row {n} holds sample {index[n]:.0f}, not {n} (a lost or repeated '
            f'message): only samples 0..{n - 1} used'
        )
    rows = rows[:n]
    return Diagnostics(
        rows[:, 0].astype(np.int64),
        np.ascontiguousarray(rows[:, 1]),
        np.ascontiguousarray(rows[:, 2]),
        np.ascontiguousarray(rows[:, 3]),
        warnings,
    )
