"""The simulator-truth channel: every contact wrench a `SimulatorTruth` handed out, in order.

``/ground_truth/contact`` carries JSON messages of two float64 arrays, ``peg`` and ``tool``
(``n x 6``, ``[f; tau]`` at the peg tip in the base frame), each byte-shuffled and base64-encoded
so that zstd finds the long runs of exact zeros (no contact) a simulation produces.  The recorder
writes one message when the backend is wrapped (both arrays empty: "this backend has simulator
truth") and one at the end of every motion and at close with what was asked since.  Values are
kept in float64 so that a replay's metrics equal the recorded run's bit for bit.
"""

from __future__ import annotations

import base64

import numpy as np

from peghole_cli.errors import RecordingError

TOPIC = "/ground_truth/contact"
KINDS = ("peg", "tool")
LAYOUT = "n x [f_x f_y f_z tau_x tau_y tau_z] float64 at the peg tip, base frame; byte planes"


def _pack(rows: np.ndarray) -> str:
    b = np.ascontiguousarray(rows, dtype="<f8").view(np.uint8).reshape(-1, 8)
    return base64.b64encode(np.ascontiguousarray(b.T).tobytes()).decode("ascii")


def _unpack(text: str, n: int) -> np.ndarray:
    raw = base64.b64decode(text.encode("ascii"), validate=True)
    if len(raw) != n * 6 * 8:
        raise ValueError(f"{len(raw)} bytes for {n} wrenches")
    planes = np.frombuffer(raw, dtype=np.uint8).reshape(8, n * 6)
    return np.ascontiguousarray(planes.T).view("<f8").reshape(n, 6).astype(np.float64)


def encode(values: dict[str, list[np.ndarray]]) -> dict:
    """The message for the wrenches of each kind (``KINDS``) asked since the last one."""
    msg: dict = {"version": 1, "layout": LAYOUT}
    for kind in KINDS:
        rows = values.get(kind, [])
        arr = np.array(rows, dtype=float).reshape(len(rows), 6)
        msg[f"n_{kind}"] = len(rows)
        msg[kind] = _pack(arr)
    return msg


def decode(msg: dict) -> dict[str, np.ndarray]:
    """``{kind: (n, 6) array}`` of one message; a malformed one is a `RecordingError`."""
    try:
        if msg.get("version") != 1:
            raise ValueError(f"unsupported version {msg.get('version')!r}")
        return {kind: _unpack(msg[kind], int(msg[f"n_{kind}"])) for kind in KINDS}
    except (ValueError, KeyError, TypeError) as exc:
        raise RecordingError(f"malformed {TOPIC} message: {exc}") from None
