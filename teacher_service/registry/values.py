"""Value requests: the checks and the request id of the service's half of the protocol.

A teacher that learns from the student's value estimates (``Teacher.needs_values``,
Self-Paced) cannot apply the report that reaches one of its update points until the
student has said what its current policy thinks of some observations (the initial
observations of the buffered episodes). The registry then answers that report with a
:class:`~teacher_service.models.ValueRequest` and applies nothing; the client sends the
same report again with a :class:`~teacher_service.models.ValueAnswer` carrying the
request's id. The proto's ``ValueRequest`` comment is the contract; this module holds the
pure parts: the id and the checks at the door.

The request id names the report and digests the observations asked about: an answer is
accepted when the service would ask for exactly those observations now, whatever else
happened meanwhile (a restart, another client's issue). The values themselves are logged
with the report event (``report_data``), so that a replay applies it as it was applied.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence

import numpy as np

__all__ = ["check_value_request_fits", "checked_values", "value_request_id"]

_REQUEST_OVERHEAD_BYTES = 512
"""More than a value request's fields other than its observations take."""


def value_request_id(task_id: str, observations: np.ndarray) -> str:
    """``<task id>/<rows>/<digest of the observations>``: the same request (the same
    report, the same observations) always has the same id, on any server."""
    rows = np.ascontiguousarray(observations, dtype="<f8")
    digest = hashlib.blake2b(rows.tobytes(), digest_size=12)
    digest.update(str(rows.shape).encode())
    return f"{task_id}/{len(rows)}/{digest.hexdigest()}"


def checked_values(values: Sequence[float] | np.ndarray, count: int) -> np.ndarray:
    """The answer's values as a float64 vector of ``count`` finite numbers, or ValueError."""
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size != count:
        raise ValueError(
            f"the value answer has {array.size} values; the request asked for {count} "
            "(one per observation, in the request's order)"
        )
    bad = [i for i, v in enumerate(array.tolist()) if not math.isfinite(v)]
    if bad:
        raise ValueError(f"values must be finite; value {bad[0]} is {array[bad[0]]}")
    return array + 0.0  # -0.0 as 0.0, as every stored number


def check_value_request_fits(observation_size: int, rows: int, max_message_bytes: int) -> None:
    """Refuse an initial observation so large that a value request of ``rows`` of them
    (the teacher's buffer) would not fit in one message of ``max_message_bytes``."""
    need = 8 * rows * observation_size + _REQUEST_OVERHEAD_BYTES
    if need > max_message_bytes:
        most = max(0, (max_message_bytes - _REQUEST_OVERHEAD_BYTES) // (8 * max(rows, 1)))
        raise ValueError(
            f"an initial observation of {observation_size} values is too large: a value "
            f"request of the teacher's {rows} buffered observations would take {need:,} "
            f"bytes, more than the server's message limit of {max_message_bytes:,}; "
            f"send at most {most} values (or lower max_context_buffer_size)"
        )
