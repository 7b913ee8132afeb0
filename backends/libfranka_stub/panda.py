"""The Panda through libfranka 0.9.2, as panda-python binds it (``panda_py.libfranka``).

panda-python's wheel ships libfranka 0.9.2 (the last release for the Panda, FCI protocol version
5) and binds ``franka::Robot::control`` with a joint-velocity callback
(``Robot.control_joint_velocity(callback(state, duration), controller_mode, limit_rate,
cutoff_frequency)``), the same shape as `interfaces.Robot.control_joint_velocities`.  libfranka
owns the 1 kHz loop; this adapter translates:

- the flange: libfranka's ``O_T_EE`` is the end-effector frame configured in Desk (the Franka Hand:
  103.4 mm along z, -45 deg about z); ours is the flange, ``O_T_EE @ inv(F_T_EE)``;
- the check before a command is sent, with libfranka's reason names: with libfranka's rate
  limiter off, velocity, acceleration and jerk against the robot's own ``dq_d``/``ddq_d`` (what the
  robot checks), so a command it would refuse never reaches it; with the limiter on (the
  default), against the controller's own previous command (the simulators' check, which catches
  a controller bug), while the limiter keeps what is sent consistent with the robot's
  ``dq_d``/``ddq_d`` when the client missed a period (the robot extrapolated it);
- the finish: when the controller says ``motion_finished`` the adapter keeps commanding a
  jerk-limited stop until the robot's ``dq_d`` is at rest, then finishes (the robot refuses a
  finish while it still moves);
- errors: libfranka's ``ControlException`` text (``Motion aborted by reflex!
  ["cartesian_reflex"]``) becomes our `ControlException` with libfranka's flag names as the reason
  and the last states as the log; network errors our `NetworkException`;
- recovery only when the operator confirms or ``backend.auto_recover`` says so.
"""

from __future__ import annotations

import math
import os
import re
import sys
import time
from collections import deque
from importlib import metadata

import numpy as np

from peghole_cli.errors import BackendUnavailable
from peghole_cli.interfaces import (
    CommandException,
    ControlException,
    NetworkException,
    RobotMode,
    RobotState,
)

INSTALL_HINT = "pip install 'peghole[panda]' (panda-python, which bundles libfranka 0.9.2)"
LOG_LENGTH = 50
REST_DQ_RAD_S = 1e-4  # the robot's dq_d below this on every joint: the arm is at rest
STOP_TIMEOUT_S = 1.0  # the longest jerk-limited stop from the velocity limits takes ~0.35 s

_MODES = {
    "kOther": RobotMode.OTHER, "kIdle": RobotMode.IDLE, "kMove": RobotMode.MOVE,
    "kGuiding": RobotMode.GUIDING, "kReflex": RobotMode.REFLEX,
    "kUserStopped": RobotMode.USER_STOPPED,
    "kAutomaticErrorRecovery": RobotMode.AUTOMATIC_ERROR_RECOVERY,
}


def import_libfranka():
    try:
        from panda_py import libfranka
    except ImportError:
        raise BackendUnavailable(f"backend libfranka_stub needs panda_py: {INSTALL_HINT}") from None
    return libfranka


def libfranka_version() -> str | None:
    """The libfranka that panda-python's wheel bundles (from its shared library's name)."""
    try:
        files = metadata.files("panda-python") or []
    except metadata.PackageNotFoundError:
        return None
    for f in files:
        m = re.search(r"libfranka[-\w]*\.so\.(\d+\.\d+\.\d+)$", str(f))
        if m:
            return m.group(1)
    return None


def robot_mode(value) -> RobotMode:
    """A libfranka ``RobotMode`` (enum or its name) as ours."""
    name = getattr(value, "name", None) or str(value).rsplit(".", 1)[-1]
    return _MODES.get(name, RobotMode.OTHER)


def column_major(values) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(4, 4).T.copy()


def reasons_from_message(message: str) -> list[str]:
    """libfranka prints the active error flags as ``["name", "name"]`` after the message."""
    m = re.search(r"\[([^\]]*)\]", message)
    if not m:
        return []
    return re.findall(r'"?([a-z_][a-zA-Z_0-9]+)"?', m.group(1))


def map_libfranka_error(exc: BaseException, log: tuple) -> Exception:
    """A libfranka error (RuntimeError with libfranka's text) as ours."""
    text = str(exc).strip()
    first = text.splitlines()[0] if text else type(exc).__name__
    low = text.lower()
    if "udp receive" in low or "tcp" in low or "server closed connection" in low or \
            "connection" in low or "network" in low:
        return NetworkException(f"lost the connection to the robot: {first}")
    if "realtime" in low or "real-time" in low:
        return CommandException(f"{first} (a real-time kernel is needed with backend.realtime: "
                                "enforce; 'ignore' runs without one, at the risk of lost periods)")
    flags = reasons_from_message(text)
    if flags:
        return ControlException(",".join(flags), " ".join(text.split()), log)
    if "rejected" in low or "not possible" in low:
        return CommandException(first)
    return ControlException("libfranka_error", " ".join(text.split()), log)


class PandaRobot:
    """`interfaces.Robot` over ``panda_py.libfranka.Robot`` (libfranka 0.9.2)."""

    def __init__(self, address: str, bc, limits=None, prompt=None):
        from peghole_cli.limits import panda_limits

        self.lf = lf = import_libfranka()
        self.bc = bc
        self.address = address
        rt = lf.RealtimeConfig.kEnforce if bc.realtime == "enforce" else lf.RealtimeConfig.kIgnore
        try:
            self.robot = lf.Robot(address, rt, LOG_LENGTH)
        except RuntimeError as exc:
            raise NetworkException(f"cannot connect to the Panda at {address}: "
                                   f"{str(exc).splitlines()[0]}") from None
        self.server_version = int(self.robot.server_version())
        self.library = libfranka_version()
        self.limits = limits or panda_limits()
        self._lim_lists = (self.limits.velocity_rad_s.tolist(),
                           self.limits.acceleration_rad_s2.tolist(),
                           self.limits.jerk_rad_s3.tolist())
        self._log: deque[RobotState] = deque(maxlen=LOG_LENGTH)
        self._F_T_EE_key: tuple | None = None
        self._EE_T_F_cached = np.eye(4)
        self._reflex: ControlException | None = None
        self._prompt = prompt
        self.stats = {"motions": 0, "periods": 0, "late_periods": 0}
        self.callback_s: deque[float] = deque(maxlen=200_000)  # wall time of each period here
        self.user_s: deque[float] = deque(maxlen=200_000)  # ... of which the controller's call
        self._configure()

    def connection_info(self) -> dict:
        return {"driver": "panda_py", "panda_python": _dist_version("panda-python"),
                "libfranka": self.library, "protocol_version": self.server_version,
                "address": self.address, "limit_rate": self.bc.limit_rate,
                "cutoff_frequency_Hz": self.bc.cutoff_frequency_Hz}

    def _configure(self) -> None:
        bc = self.bc
        try:
            self.robot.set_collision_behavior(
                list(bc.lower_torque_thresholds_Nm), list(bc.upper_torque_thresholds_Nm),
                list(bc.lower_force_thresholds_N), list(bc.upper_force_thresholds_N))
            self.robot.set_joint_impedance(list(bc.joint_impedance_Nm_per_rad))
            self.robot.set_load(float(bc.load_mass_kg), list(bc.load_com_m),
                                list(bc.load_inertia_kgm2))
        except RuntimeError as exc:
            raise map_libfranka_error(exc, ()) from None

    # ------------------------------------------------------------------ state

    def _EE_T_F(self, F_T_EE_values) -> np.ndarray:
        """inv(F_T_EE), cached: the end effector changes only when Desk or setEE changes it."""
        key = tuple(F_T_EE_values)
        if key != self._F_T_EE_key:
            F_T_EE = column_major(key)
            R, p = F_T_EE[:3, :3], F_T_EE[:3, 3]
            inv = np.eye(4)
            inv[:3, :3] = R.T
            inv[:3, 3] = -R.T @ p
            self._F_T_EE_key, self._EE_T_F_cached = key, inv
        return self._EE_T_F_cached

    def _convert(self, raw) -> RobotState:
        O_T_EE = column_major(raw.O_T_EE)
        flange = O_T_EE @ self._EE_T_F(raw.F_T_EE)
        flange[3] = (0.0, 0.0, 0.0, 1.0)
        s = RobotState(time_ns=int(raw.time.to_msec()) * 1_000_000,
                       q=np.array(raw.q, dtype=float), dq=np.array(raw.dq, dtype=float),
                       tau_J=np.array(raw.tau_J, dtype=float), dq_d=np.array(raw.dq_d, dtype=float),
                       O_T_EE=flange, robot_mode=robot_mode(raw.robot_mode))
        self._log.append(s)
        return s

    def time_ns(self) -> int:
        return self._log[-1].time_ns if self._log else 0

    def read_once(self) -> RobotState:
        try:
            return self._convert(self.robot.read_once())
        except RuntimeError as exc:
            raise map_libfranka_error(exc, tuple(self._log)) from None

    # ------------------------------------------------------------------ control

    def _check(self, dq, dq_d, ddq_d) -> None:
        """What the robot checks on the next command, against ``dq_d`` / ``ddq_d``.

        Plain Python over the 7 joints: for 7 numbers it is several times faster than numpy's
        per-call overhead, and it runs inside the 1 ms period.
        """
        lim, tol = self._lim_lists, 1.0 + 1e-6
        dq = [float(v) for v in dq]
        if len(dq) != 7 or not all(math.isfinite(v) for v in dq):
            raise ControlException("invalid_command",
                                   f"joint velocity command must be 7 finite values, got {dq!r}")
        worst = None
        for j in range(7):
            acc = (dq[j] - dq_d[j]) * 1e3
            jerk = (acc - ddq_d[j]) * 1e3
            for k, (value, bound) in enumerate(((dq[j], lim[0][j]), (acc, lim[1][j]),
                                                (jerk, lim[2][j]))):
                if abs(value) > bound * tol and (worst is None or k < worst[0] or (
                        k == worst[0] and abs(value) / bound > abs(worst[2]) / worst[3])):
                    worst = (k, j, value, bound)
        if worst is not None:
            k, j, value, bound = worst
            name = ("joint_motion_generator_velocity_limits_violation",
                    "joint_motion_generator_velocity_discontinuity",
                    "joint_motion_generator_acceleration_discontinuity")[k]
            raise ControlException(name, f"joint {j + 1}: |{value:.4g}| exceeds the limit "
                                   f"{bound:.4g} (not sent to the robot)", tuple(self._log))

    def _stop_step(self, dq_d: np.ndarray, ddq_d: np.ndarray) -> np.ndarray:
        """One period of a jerk-limited stop from the robot's dq_d / ddq_d (half the limits)."""
        from peghole_cli.control.limits import limit_rate

        return limit_rate(np.zeros(7), dq_d, ddq_d, self.limits, margin=0.5)

    def control_joint_velocities(self, callback) -> RobotState:
        lf = self.lf
        if self._reflex is not None:
            raise CommandException("the robot is in reflex mode after "
                                   f"{self._reflex.reason}: call automatic_error_recovery()")
        box: dict = {"error": None, "finishing": False, "stop_t": 0.0, "first": None}
        check = not self.bc.limit_rate
        self.stats["motions"] += 1
        # The first period is computed before the motion starts: it is where a controller loads
        # its compiled code and allocates (tens of ms, far over the 1 ms budget: the robot would
        # count 20 lost packets).  The robot is at rest between motions, so the state read now is
        # the motion's first state; libfranka's first callback sends the command computed here.
        s0 = self.read_once()
        if s0.robot_mode == RobotMode.REFLEX:
            raise CommandException("the robot is in reflex mode: call automatic_error_recovery()")
        # what the command is checked against: with libfranka's rate limiter on, the controller's
        # own previous command (the simulators' check: a controller bug is caught, and the limiter
        # makes the signal sent consistent with the robot's dq_d/ddq_d even after a lost packet);
        # with it off, the robot's dq_d/ddq_d (what the robot itself will check)
        own = {"dq": s0.dq_d.copy(), "ddq": np.zeros(7)}
        first = callback(s0, 0.0)
        dq0 = np.asarray(first.dq, dtype=float)
        try:
            self._check(dq0, own["dq"], own["ddq"])
        except ControlException as exc:
            self._reflex = exc  # as the robot would be: recovery before the next motion
            raise
        own["ddq"], own["dq"] = (dq0 - own["dq"]) / 1e-3, dq0
        box["first"] = first

        def cb(raw, duration):
            try:
                t0 = time.perf_counter()
                s = self._convert(raw)
                period = duration.to_sec()
                self.stats["periods"] += 1
                if period > 0.0015:
                    self.stats["late_periods"] += 1
                ddq_d = raw.ddq_d
                if box["finishing"]:
                    box["stop_t"] += period
                    if np.abs(s.dq_d).max() < REST_DQ_RAD_S and max(map(abs, ddq_d)) < 1e-2:
                        return lf.motion_finished(lf.JointVelocities([0.0] * 7))
                    if box["stop_t"] > STOP_TIMEOUT_S:
                        raise ControlException("motion_finish_timeout",
                                               "the robot's dq_d did not come to rest",
                                               tuple(self._log))
                    # libfranka's limiter ramps a zero command down within the limits itself
                    dq = self._stop_step(s.dq_d, np.array(ddq_d)) if check else np.zeros(7)
                    return lf.JointVelocities(dq.tolist())
                if box["first"] is not None:
                    # libfranka raised this thread to SCHED_FIFO where it could: record it
                    self.stats["sched_fifo"] = os.sched_getscheduler(0) == os.SCHED_FIFO
                    cmd, box["first"] = box["first"], None
                    dq = np.asarray(cmd.dq, dtype=float)
                    if check:
                        self._check(dq, s.dq_d, ddq_d)
                else:
                    t1 = time.perf_counter()
                    cmd = callback(s, period)
                    self.user_s.append(time.perf_counter() - t1)
                    dq = np.asarray(cmd.dq, dtype=float)
                    if check:
                        self._check(dq, s.dq_d, ddq_d)
                    else:
                        self._check(dq, own["dq"], own["ddq"])
                        own["ddq"], own["dq"] = (dq - own["dq"]) * 1e3, dq
                if cmd.motion_finished:
                    box["finishing"] = True
                self.callback_s.append(time.perf_counter() - t0)
                return lf.JointVelocities(dq.tolist())
            except BaseException as exc:  # libfranka cancels the motion (StopMove) and rethrows
                box["error"] = exc
                raise

        try:
            self.robot.control_joint_velocity(
                cb, lf.ControllerMode.kJointImpedance, self.bc.limit_rate,
                float(self.bc.cutoff_frequency_Hz))
        except BaseException as exc:  # noqa: BLE001 - sorted below
            raised = box["error"]  # ours (the check, the controller): libfranka cancelled
            if raised is not None:
                if isinstance(raised, ControlException):
                    self._reflex = raised
                raise raised from None
            mapped = map_libfranka_error(exc, tuple(self._log))
            if isinstance(mapped, ControlException):
                self._reflex = mapped
            if os.environ.get("PEGHOLE_FCI_VERBOSE"):
                t = np.array(self.callback_s)
                worst = np.argsort(t)[-5:][::-1]
                print(f"[libfranka_stub] {len(t)} periods; slowest callbacks: "
                      + ", ".join(f"#{i} {t[i] * 1e3:.2f} ms" for i in worst), file=sys.stderr)
            raise mapped from None
        return self.read_once()

    def stop(self) -> None:
        try:
            self.robot.stop()
        except RuntimeError as exc:
            raise map_libfranka_error(exc, tuple(self._log)) from None

    def automatic_error_recovery(self) -> None:
        what = self._reflex.reason if self._reflex is not None else "an error"
        if not self.bc.auto_recover:
            confirmed = self._prompt(what) if self._prompt is not None else _ask_operator(what)
            if not confirmed:
                detail = f": {self._reflex.message}" if self._reflex is not None else ""
                raise CommandException(
                    f"{what}{detail}; automatic error recovery needs the operator's confirmation "
                    "(run on a terminal, or set backend.auto_recover: true)")
        try:
            self.robot.automatic_error_recovery()
        except RuntimeError as exc:
            raise map_libfranka_error(exc, tuple(self._log)) from None
        self._reflex = None


def _ask_operator(what: str) -> bool:
    if not sys.stdin or not sys.stdin.isatty():
        return False
    answer = input(f"The robot stopped ({what}). Check the cell, then type 'yes' to run "
                   "automatic error recovery: ")
    return answer.strip().lower() in ("y", "yes")


def _dist_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


__all__ = ["PandaRobot", "libfranka_version", "map_libfranka_error", "reasons_from_message"]
