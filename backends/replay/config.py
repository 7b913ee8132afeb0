"""The replay backend's config section (``backend: {kind: replay, ...}``), beside its code.

The registry (`peghole_cli.registry`) imports this module to validate a ``backend`` section of
this kind.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from peghole_cli.config import BackendSection


class ReplayBackendConfig(BackendSection):
    kind: Literal["replay"] = "replay"
    recording: str = Field("", description="Path of the MCAP recording to serve.")
    atol: float = Field(
        0.0, ge=0.0, le=1e3,
        description=(
            "Absolute tolerance when comparing replayed commands with recorded ones (0 = "
            "bit-exact)."
        ),
    )
