"""The backend contract suite on pybullet (DIRECT mode, TinyRenderer images)."""

from __future__ import annotations

import pytest

pytest.importorskip("pybullet")

from tests.backend_contract import SimulatedBackendContract, contract_config  # noqa: E402


class TestPybulletBackend(SimulatedBackendContract):
    @pytest.fixture(scope="class")
    @classmethod
    def make_backend(cls):
        from backends.pybullet.backend import PybulletBackend

        made = []

        def make(seed: int = 0):
            made.append(PybulletBackend(contract_config(seed, kind="pybullet")))
            return made[-1]

        yield make
        for b in made:
            b.close()
