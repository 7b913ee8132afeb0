"""A third party's backend: MuJoCo's cell behind a section of its own (``backend.kind: mysim``).

It is found only through its distribution's ``peghole.backends`` entry point
(``../mysim_peghole-0.1.dist-info/entry_points.txt``) and brings its own config model: peghole
knows neither name.  ``greeting`` and ``opened_file`` show that the YAML section reached the
backend; the world is the MuJoCo backend's, so the pipeline's stages really run on it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

from pydantic import Field

from backends.mujoco.backend import MujocoBackend
from backends.mujoco.config import MujocoBackendConfig
from peghole_cli.config import BackendSection, Config
from peghole_cli.interfaces import BackendBase, GroundTruth, SimulatorTruth


class MySimConfig(BackendSection):
    kind: Literal["mysim"] = "mysim"
    timestep_s: float = Field(0.001, gt=0.0, le=0.001, description="Physics time step [s].")
    greeting: str = Field("hello", min_length=1, max_length=40,
                          description="Printed on stderr when the backend opens.")
    opened_file: str = Field("", max_length=4096,
                             description="If set, the greeting is also written to this file.")


class MySimBackend(BackendBase):
    name = "mysim"
    config_model = MySimConfig

    def __init__(self, config: Config):
        bc = MySimConfig.of(config)
        inner = config.model_copy(update={"backend": MujocoBackendConfig(
            timestep_s=bc.timestep_s)})
        self._inner = MujocoBackend(inner)
        self.config = config
        print(f"[mysim] {bc.greeting}", file=sys.stderr, flush=True)
        if bc.opened_file:
            Path(bc.opened_file).write_text(bc.greeting + "\n")

    @property
    def robot(self):
        return self._inner.robot

    @property
    def camera(self):
        return self._inner.camera

    def ground_truth(self) -> GroundTruth:
        return self._inner.ground_truth()

    def sim_truth(self) -> SimulatorTruth:
        return self._inner

    def place_calibration_target(self, present: bool) -> None:
        self._inner.place_calibration_target(present)

    def close(self) -> None:
        self._inner.close()
