"""The backend contract suite on MuJoCo."""

from __future__ import annotations

import pytest

import backends.mujoco  # noqa: F401  (chooses MUJOCO_GL=egl before mujoco is imported)

pytest.importorskip("mujoco")

from tests.backend_contract import SimulatedBackendContract, contract_config  # noqa: E402


def mujoco_workpiece_distance(backend, part: str, max_m: float = 0.01) -> float:
    """Signed distance of the peg or the fingers to the workpiece's collision geoms
    (``mj_geomDistance``, the narrow phase the contacts use); ``inf`` beyond ``max_m``."""
    import mujoco

    from backends.mujoco.world import PEG

    m, d = backend.model, backend.data
    bodies = {"peg": None, "fingers": ("panda_leftfinger", "panda_rightfinger")}[part]
    if bodies is None:
        mine = [m.geom(PEG).id]
    else:
        mine = [g for g in range(m.ngeom)
                if m.body(m.geom_bodyid[g]).name in bodies and m.geom_contype[g]]
    wp = m.body("workpiece").id
    theirs = [g for g in range(m.ngeom) if m.geom_bodyid[g] == wp and m.geom_contype[g]]
    dist = min(mujoco.mj_geomDistance(m, d, a, b, max_m, None) for a in mine for b in theirs)
    return float("inf") if dist >= max_m else float(dist)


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

    @pytest.fixture(scope="class")
    @classmethod
    def workpiece_distance(cls):
        return mujoco_workpiece_distance

