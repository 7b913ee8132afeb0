"""``peghole check``: what a cell has connected, and what is missing (with the install command).

For the libfranka_stub backend: the drivers (panda-python and the libfranka it bundles,
pyrealsense2), the robot (TCP 1337 reachable, then libfranka's Connect: the protocol version it
speaks), the camera (serial, firmware, whether it streams the configured IR 1/2 Y8 mode) or the
recording to play back.  With ``driver: fci_emulator`` it starts the emulated cell and connects to
it as a run would.  Exit 0 when everything the config needs is there, 1 when something is missing.
"""

from __future__ import annotations

import socket

import click

from peghole_cli.commands.common import config_options, load

INSTALL = "pip install 'peghole[panda]'"


def _line(ok: bool | None, what: str, detail: str) -> str:
    mark = {True: "ok     ", False: "MISSING", None: "-      "}[ok]
    return f"{mark}  {what:<10} {detail}"


def driver_status() -> list[tuple[bool, str, str]]:
    """(ok, what, detail) for the two drivers, found without connecting to anything."""
    import importlib.util

    rows = []
    if importlib.util.find_spec("panda_py") is None:
        rows.append((False, "libfranka", f"panda-python is not installed: {INSTALL}"))
    else:
        from backends.libfranka_stub.panda import _dist_version, libfranka_version

        lib = libfranka_version()
        rows.append((lib == "0.9.2", "libfranka",
                     f"{lib or 'unknown'} (panda-python {_dist_version('panda-python')}); a Panda "
                     "(system 4.x, protocol 5) needs 0.9.2"))
    if importlib.util.find_spec("pyrealsense2") is None:
        rows.append((False, "librealsense", f"pyrealsense2 is not installed: {INSTALL}"))
    else:
        from backends.libfranka_stub.panda import _dist_version

        rows.append((True, "librealsense", f"pyrealsense2 {_dist_version('pyrealsense2')}"))
    return rows


def _robot(bc) -> tuple[bool, str]:
    try:
        with socket.create_connection((bc.robot_ip, 1337), timeout=2.0):
            pass
    except OSError as exc:
        return False, (f"{bc.robot_ip}:1337 unreachable ({exc.strerror or exc}); check the cable, "
                       "the PC's address on the robot's network and that FCI is enabled in Desk")
    from backends.libfranka_stub.panda import import_libfranka

    lf = import_libfranka()
    try:
        robot = lf.Robot(bc.robot_ip, lf.RealtimeConfig.kIgnore)
    except RuntimeError as exc:  # panda-python names the build for another protocol version
        return False, f"{bc.robot_ip}: {str(exc).splitlines()[0]}"
    version = robot.server_version()
    mode = robot.read_once().robot_mode
    del robot
    return True, f"{bc.robot_ip}: FCI protocol version {version}, robot mode {mode.name}"


def _camera(bc, cam) -> tuple[bool, str]:
    import pyrealsense2 as rs

    if bc.camera == "realsense_file":
        from pathlib import Path

        ok = bool(bc.camera_file) and Path(bc.camera_file).is_file()
        return ok, f"recording {bc.camera_file}" + ("" if ok else " not found")
    devices = list(rs.context().query_devices())
    if not devices:
        return False, "no RealSense camera connected (USB 3 port? rs-enumerate-devices lists it)"
    found = []
    for d in devices:
        serial = d.get_info(rs.camera_info.serial_number)
        if bc.camera_serial and serial != bc.camera_serial:
            continue
        name = d.get_info(rs.camera_info.name)
        fw = d.get_info(rs.camera_info.firmware_version)
        modes = set()
        for sensor in d.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.stream_type() == rs.stream.infrared and p.format() == rs.format.y8:
                    v = p.as_video_stream_profile()
                    modes.add((p.stream_index(), v.width(), v.height(), p.fps()))
        want = [(i, cam.width_px, cam.height_px, bc.camera_fps) for i in (1, 2)]
        has = all(w in modes for w in want)
        found.append((has, f"{name} {serial} firmware {fw}: IR 1+2 Y8 {cam.width_px}x"
                           f"{cam.height_px}@{bc.camera_fps} "
                           f"{'available' if has else 'NOT offered'}"))
    if not found:
        return False, f"no camera with serial {bc.camera_serial} (found {len(devices)} other)"
    return found[0]


def _emulated(config) -> list[tuple[bool, str, str]]:
    from backends.libfranka_stub.backend import LibfrankaStubBackend

    backend = LibfrankaStubBackend(config)
    try:
        info = backend.connection_info()
        frame = backend.camera.capture()
        cal = backend.camera.device_calibration()
        return [(True, "robot", f"FCI emulator at {info['address']}: protocol version "
                                f"{info['protocol_version']}, client libfranka "
                                f"{info['libfranka']}"),
                (True, "camera", f"software_device {backend.camera.source.serial}: IR 1+2 Y8 "
                                 f"{frame.left.shape[1]}x{frame.left.shape[0]}, baseline "
                                 f"{cal.baseline_m * 1e3:.1f} mm")]
    finally:
        backend.close()


@click.command("check")
@config_options
def check_cmd(config_path, overrides):
    """Tell what is connected (robot, libfranka, camera) and what is missing."""
    _, cfg = load(config_path, overrides)
    bc = cfg.backend
    if bc.kind != "libfranka_stub":
        click.echo(f"backend {bc.kind}: a simulator, nothing to connect; `peghole backends` lists "
                   "what is installed")
        return 0
    rows: list[tuple[bool | None, str, str]] = list(driver_status())
    drivers_ok = all(ok for ok, _, _ in rows)
    if drivers_ok and bc.driver == "fci_emulator":
        from peghole_cli.errors import BackendUnavailable
        from peghole_cli.interfaces import FrankaException

        try:
            rows += _emulated(cfg)
        except (BackendUnavailable, FrankaException, OSError) as exc:
            rows.append((False, "robot", f"the emulated cell did not come up: {exc}"))
    elif drivers_ok:
        ok, detail = _robot(bc)
        rows.append((ok, "robot", detail))
        ok, detail = _camera(bc, cfg.camera)
        rows.append((ok, "camera", detail))
    else:
        rows.append((None, "robot", "not checked without the drivers"))
    for status, what, detail in rows:
        click.echo(_line(status, what, detail))
    missing = [what for ok, what, _ in rows if ok is False]
    if missing:
        click.echo(f"missing: {', '.join(missing)}", err=True)
        return 1
    return 0
