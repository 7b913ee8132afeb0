"""The backend contract suite on MuJoCo."""

from __future__ import annotations

import pytest

import backends.mujoco  # noqa: F401  (chooses MUJOCO_GL=egl before mujoco is imported)

pytest.importorskip("mujoco")

from tests.backend_contract import SimulatedBackendContract, contract_config  # noqa: E402


class TestMujocoBackend(SimulatedBackendContract):
    @pytest.fixture(scope="class")
    @classmethod
    def make_backend(cls):
        from backends.mujoco.backend import MujocoBackend

        made = []

        def make(seed: int = 0):
            made.append(MujocoBackend(contract_config(seed)))
            return made[-1]

        yield make
        for b in made:
            b.close()
