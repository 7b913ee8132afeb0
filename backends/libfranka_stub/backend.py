"""The libfranka_stub backend: a real Panda + D435, or the same cell through the FCI emulator.

The folder keeps its historical name; nothing in it is a stub any more.  The robot is driven by
the unmodified libfranka 0.9.2 that panda-python bundles (`panda.PandaRobot`); the camera by
librealsense (`camera.RealsenseStereo`).  ``backend.driver``:

- ``panda_py``: the Panda at ``backend.robot_ip``; ``backend.camera`` ``realsense`` (a D435) or
  ``realsense_file`` (a recording).  No ground truth.
- ``fci_emulator``: peghole starts the FCI emulator (`fci_emulator`, the MuJoCo cell behind the
  robot's network protocol) on a free loopback address, connects the same libfranka client to
  it, and stops it on close.  ``camera: emulated`` feeds the emulator's renders through a
  librealsense software_device into the same camera driver.  Ground truth comes from the
  emulator's world (metrics and tests only), with what the client connected with.
"""

from __future__ import annotations

import sys

from backends.libfranka_stub.config import LibfrankaStubConfig
from peghole_cli.errors import BackendUnavailable
from peghole_cli.interfaces import BackendBase


class LibfrankaStubBackend(BackendBase):
    name = "libfranka_stub"
    config_model = LibfrankaStubConfig

    def __init__(self, config):
        from backends.libfranka_stub.camera import (
            DeviceSource,
            FileSource,
            RealsenseStereo,
            SoftwareSource,
            import_rs,
        )
        from backends.libfranka_stub.panda import PandaRobot, import_libfranka

        bc = LibfrankaStubConfig.of(config)
        self.config = config
        self._emulator = None
        self._cell = None
        self._camera = None
        self._robot = None
        if bc.camera == "emulated" and bc.driver != "fci_emulator":
            raise BackendUnavailable("backend.camera 'emulated' needs backend.driver fci_emulator")
        import_libfranka()  # say what is missing before an emulator is started
        rs = import_rs()
        try:
            if bc.driver == "fci_emulator":
                from backends.libfranka_stub.emulated_cell import CellClient, EmulatorProcess

                self._emulator = EmulatorProcess.start(config)
                self._cell = CellClient(self._emulator.host, self._emulator.cell_port,
                                        process=self._emulator)
                address = self._emulator.host
            else:
                address = bc.robot_ip
            self._robot = PandaRobot(address, bc)
            info = self._robot.connection_info()
            print(f"[libfranka_stub] connected to the robot at {address}: libfranka "
                  f"{info['libfranka']} (panda-python {info['panda_python']}), FCI protocol "
                  f"version {info['protocol_version']}", file=sys.stderr, flush=True)
            cam = config.camera
            source: SoftwareSource | DeviceSource  # FileSource is a DeviceSource
            if bc.camera == "emulated":
                assert self._cell is not None  # "emulated" needs fci_emulator (checked above)
                source = SoftwareSource(rs, self._cell.calibration(), self._cell.frame,
                                        fps=bc.camera_fps)
            elif bc.camera == "realsense_file":
                if not bc.camera_file:
                    raise BackendUnavailable("backend.camera realsense_file needs "
                                             "backend.camera_file")
                source = FileSource(rs, bc.camera_file)
            else:
                source = DeviceSource(rs, cam.width_px, cam.height_px, bc.camera_fps,
                                      bc.camera_serial)
            self._camera = RealsenseStereo(source)
        except BaseException:
            self.close()
            raise

    @property
    def robot(self):
        return self._robot

    @property
    def camera(self):
        return self._camera

    def connection_info(self) -> dict:
        if self._robot is None:
            raise BackendUnavailable("the robot is not connected (the backend is closed)")
        info = self._robot.connection_info()
        if self._cell is not None:
            emu = self._cell.info()
            info["emulator"] = {"host": emu["host"], "protocol_version": emu["protocol_version"],
                                "client_protocol_version": emu["client_protocol_version"]}
        return info

    def ground_truth(self):
        if self._cell is None:
            return None
        gt = self._cell.ground_truth()
        gt.extras["fci_connection"] = self.connection_info()
        return gt

    def sim_truth(self) -> None:
        """None, with the emulator too: its MuJoCo world runs in the emulator's process, and a
        contact query per 1 ms period over the cell port would load the loop it measures."""
        return None

    def place_calibration_target(self, present: bool) -> None:
        if self._cell is not None:
            self._cell.place_target(present)
            return
        what = ("Place the calibration target at scene.target.xyz_m" if present
                else "Remove the calibration target")
        if not sys.stdin or not sys.stdin.isatty():
            raise BackendUnavailable(f"{what}: the operator has to do this, and this run has no "
                                     "terminal")
        input(f"{what}, then press Enter ")

    def close(self) -> None:
        for part in (self._camera, self._cell):
            if part is not None:
                try:
                    part.close()
                except Exception:  # noqa: BLE001 - closing what may be half-open
                    pass
        self._camera = self._cell = None
        self._robot = None  # libfranka's Robot closes its connection when released
        if self._emulator is not None:
            self._emulator.close()
            self._emulator = None


__all__ = ["LibfrankaStubBackend"]
