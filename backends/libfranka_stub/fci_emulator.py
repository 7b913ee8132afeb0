"""An emulator of the Panda's FCI network interface (libfranka 0.9.2, protocol version 5).

A separate process (libfranka holds the client's GIL while it controls) that listens on a loopback
address: TCP 1337 for the commands (Connect, Move, StopMove, the setters,
AutomaticErrorRecovery), UDP 1338 for the 1 kHz exchange (RobotState out to the client's port,
RobotCommand in).  Behind it is the MuJoCo world of backends/mujoco -- the same Panda, workpiece,
peg and eye-in-hand camera -- whose emulated internal joint loop tracks the received ``dq_c``.

What the robot enforces, it enforces here (names are libfranka's ``franka::Errors``):
- the joint velocity motion generator's limits of 0.9.2 on ``dq_c`` and its finite differences:
  velocity -> ``joint_motion_generator_velocity_limits_violation``, acceleration ->
  ``joint_motion_generator_velocity_discontinuity``, jerk ->
  ``joint_motion_generator_acceleration_discontinuity``; the joint range ->
  ``joint_position_limits_violation``; contact force over the upper collision threshold ->
  ``cartesian_reflex``;
- a period without a fresh command is extrapolated at constant acceleration; 20 in a row abort with
  ``communication_constraints_violation``;
- a finishing command while the arm still moves aborts (libfranka then reports "Motion finished
  commanded, but the robot is still moving!");
- reflex mode refuses Move until AutomaticErrorRecovery.

The emulator's own scheduling jitter is not the client's fault: when its 1 kHz tick is late by more
than 3 ms (the process was not scheduled) it re-bases its clock instead of counting the periods it
missed as lost packets.  Faults are injected on demand (``--latency-ms``, ``--loss``,
``--stall-ms``, ``--reflex``, ``--kill``): see `Faults`.

A second TCP port (the "cell" port, JSON + raw bytes, not part of FCI) serves what a real cell has
beside the robot: the camera's frames (rendered at the current pose), the calibration target
(placed by the emulator instead of an operator) and, for metrics and tests only, the ground truth.

Run: ``python -m backends.libfranka_stub.fci_emulator --config CONFIG.yaml --host 127.0.0.1``; it
prints one ``ready {json}`` line when it listens.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from backends.libfranka_stub import fci_protocol as P

DT = 1e-3
MAX_LOST_IN_ROW = 20  # libfranka 0.9.2 / Panda: communication_constraints_violation after this
FINISH_DQ_TOL = 1e-3  # rad/s: a finishing command faster than this is "still moving"
LATE_S = 0.5e-3


def hand_F_T_NE() -> np.ndarray:
    """The Franka Hand as Desk sets it: 103.4 mm along the flange z, turned -45 deg about z."""
    c, s = np.cos(-np.pi / 4), np.sin(-np.pi / 4)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[2, 3] = 0.1034
    return T


@dataclass
class Faults:
    """Faults to inject.  Motions are counted from 1 (each Move request is one)."""

    latency_ms: float = 0.0       # each command becomes usable this long after it arrived
    loss: float = 0.0             # probability of dropping each command
    stall_ms: float = 0.0         # commands dropped for this long ...
    stall_motion: int = 0         # ... in this motion (0: none) ...
    stall_at_s: float = 0.0       # ... from this time into it
    reflex: str = ""              # a libfranka error name to raise ...
    reflex_motion: int = 0        # ... in this motion ...
    reflex_at_s: float = 0.0      # ... at this time into it
    kill_motion: int = 0          # the emulator kills itself (SIGKILL) in this motion ...
    kill_at_s: float = 0.0        # ... at this time into it
    grace_ms: float = 0.0         # not a fault: how long a tick may wait for a late answer
    seed: int = 0


@dataclass
class Motion:
    index: int
    command_id: int
    controller_mode: int
    ticks: int = 0
    lost_in_row: int = 0
    last_command_id: int = 0


class FciEmulator:
    def __init__(self, config, host: str, faults: Faults, cell_port: int = 1339,
                 command_port: int = P.COMMAND_PORT, state_port: int = P.STATE_PORT):
        from backends.mujoco.backend import MujocoBackend
        from peghole_cli.config import Config
        from peghole_cli.limits import panda_limits

        data = config.model_dump(mode="json")
        data["backend"] = {"kind": "mujoco"}
        self.world = MujocoBackend(Config.model_validate(data))
        self.robot = self.world.robot
        self.limits = panda_limits()
        self.faults = faults
        self.rng = np.random.default_rng(faults.seed)
        self.lock = threading.RLock()
        self.host = host
        self.shutdown = False
        self.parent_pid = 0

        # robot-side settings (the setters)
        self.F_T_NE = hand_F_T_NE()
        self.NE_T_EE = np.eye(4)
        self.EE_T_K = np.eye(4)
        self.m_ee, self.F_x_Cee = 0.73, np.array([-0.01, 0.0, 0.03])
        self.I_ee = np.diag([0.001, 0.0025, 0.0017]).ravel()
        self.m_load, self.F_x_Cload, self.I_load = 0.0, np.zeros(3), np.zeros(9)
        self.collision = {"lower_torque": np.full(7, 20.0), "upper_torque": np.full(7, 20.0),
                          "lower_force": np.full(6, 20.0), "upper_force": np.full(6, 20.0)}
        self.joint_impedance = np.array([3000, 3000, 3000, 2500, 2500, 2000, 2000], float)
        self.settings_log: list[dict] = []

        # robot state
        self.message_id = 1
        self.robot_mode = P.RobotMode.IDLE
        self.reflex_reason = np.zeros(41, np.uint8)
        self.motion: Motion | None = None
        self.n_motions = 0
        self.dq_c = np.zeros(7)
        self.ddq_c = np.zeros(7)
        self.success = deque([1] * 100, maxlen=100)
        self.n_success = 100
        self._static_dirty = True
        self._reflex_dirty = True
        self._F_T_EE = np.eye(4)
        self._idle_bytes: bytearray | None = None
        self._idle_key = -1
        self.pending: deque = deque()  # (usable_at, message_id, dq_c, finished)
        self.state = np.zeros((), P.ROBOT_STATE)
        self.tick_us: deque = deque(maxlen=20000)
        self.stats = {"ticks": 0, "lost": 0, "rebased": 0, "max_late_ms": 0.0, "commands": 0}

        # sockets
        self.client: tuple[str, int] | None = None
        self.client_version: int | None = None
        self.tcp_conn: socket.socket | None = None
        self.tcp_send_lock = threading.Lock()
        self.tcp = socket.create_server((host, command_port))
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind((host, state_port))
        self.udp.setblocking(False)
        self.cell = socket.create_server((host, cell_port))
        self.cell_port = cell_port

    # ------------------------------------------------------------------ the 1 kHz loop

    def run(self) -> None:
        threading.Thread(target=self._serve_commands, daemon=True).start()
        threading.Thread(target=self._serve_cell, daemon=True).start()
        _realtime_priority()
        next_t = time.perf_counter()
        while not self.shutdown:
            now = time.perf_counter()
            if now < next_t:
                time.sleep(next_t - now)
                now = time.perf_counter()
            late = now - next_t
            self.stats["max_late_ms"] = max(self.stats["max_late_ms"], late * 1e3)
            if late > LATE_S:
                # this process was not scheduled in time: the tick happens now and the clock is
                # re-based, never caught up in a burst that would leave the client no time to
                # answer (the emulator's jitter is not the client's lost packet)
                self.stats["rebased"] += 1
                next_t = now
            if self.faults.grace_ms > 0 and self.motion is not None:
                now = self._wait_for_answer(now)
            with self.lock:
                self._tick(now)
            self.tick_us.append((time.perf_counter() - now) * 1e6)
            next_t += DT
            if (self.parent_pid and self.stats["ticks"] % 200 == 0
                    and os.getppid() != self.parent_pid):
                os._exit(0)  # whoever started the emulator is gone: never outlive it

    def _wait_for_answer(self, now: float) -> float:
        """Grace for a machine without a real-time kernel: hold the tick up to ``grace_ms`` for
        the answer to the last state (the robot's clock slows, nothing is extrapolated).  A real
        Panda does not wait; 0 (the default) is the robot's behaviour."""
        import select

        deadline = now + self.faults.grace_ms * 1e-3
        while True:
            with self.lock:
                self._receive(now)
                if any(item[1] == self.message_id for item in self.pending):
                    return now
            left = deadline - now
            if left <= 0:
                return now
            select.select([self.udp], [], [], left)
            now = time.perf_counter()

    def _receive(self, now: float) -> None:
        while True:
            try:
                data = self.udp.recv(4096)
            except BlockingIOError:
                return
            if len(data) != P.ROBOT_COMMAND.itemsize:
                continue
            cmd = np.frombuffer(data, P.ROBOT_COMMAND, count=1)[0]
            self.stats["commands"] += 1
            if self.faults.loss > 0 and self.rng.random() < self.faults.loss:
                continue
            self.pending.append((now + self.faults.latency_ms * 1e-3, int(cmd["message_id"]),
                                 np.array(cmd["dq_c"], float),
                                 bool(cmd["motion_generation_finished"])))

    def _fresh_command(self, now: float, m: Motion):
        """The command that answers the last state sent, if it is usable now.

        Like the robot, the emulator takes a command only in the period after the state it
        answers; one that comes later is stale and dropped (the period was extrapolated).
        """
        best = None
        while self.pending and self.pending[0][0] <= now:
            item = self.pending.popleft()
            if item[1] == self.message_id:
                best = item
            else:
                self.stats["stale"] = self.stats.get("stale", 0) + 1
        while self.pending and self.pending[0][1] < self.message_id:
            self.pending.popleft()
            self.stats["stale"] = self.stats.get("stale", 0) + 1
        return best

    def _in_fault_window(self, motion: int, at_s: float, t_s: float,
                         length_s: float | None = None) -> bool:
        """In motion ``motion`` (from 1), from ``at_s`` on (for ``length_s`` if given)."""
        m = self.motion
        if motion <= 0 or m is None or m.index != motion or t_s < at_s:
            return False
        return length_s is None or t_s <= at_s + length_s

    def _tick(self, now: float) -> None:
        """One robot cycle: take the command, send the state, then run the cycle's physics.

        The state is the measurement at the start of the cycle and goes out before the physics
        of the cycle runs, as on the robot; the client's 1 ms to answer is not eaten by the
        emulator's simulation step (which runs while the client computes).
        """
        self.stats["ticks"] += 1
        self._receive(now)
        m = self.motion
        run_physics = False
        if m is not None:
            run_physics = self._motion_tick(now, m)
        else:
            self.pending.clear()
        self.message_id += 1
        self._send_state()
        if run_physics:
            self._physics()

    def _motion_tick(self, now: float, m: Motion) -> bool:
        """Take this cycle's command (or extrapolate); False when the motion ended."""
        f = self.faults
        m.ticks += 1
        t_s = m.ticks * DT
        if f.kill_motion and self._in_fault_window(f.kill_motion, f.kill_at_s, t_s):
            print(f"[fci-emulator] killed (fault) {t_s:.3f} s into motion {m.index}",
                  file=sys.stderr, flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
        if f.reflex and self._in_fault_window(f.reflex_motion, f.reflex_at_s, t_s):
            self._reflex([f.reflex])
            return False
        cmd = self._fresh_command(now, m)
        if cmd is not None and f.stall_ms > 0 and self._in_fault_window(
                f.stall_motion, f.stall_at_s, t_s, f.stall_ms * 1e-3):
            cmd = None
        V, A, J = (self.limits.velocity_rad_s, self.limits.acceleration_rad_s2,
                   self.limits.jerk_rad_s3)
        tol = 1.0 + 1e-6
        flags: list[str] = []
        finished = False
        if cmd is None:
            m.lost_in_row += 1
            self.stats["lost"] += 1
            self.n_success -= self.success[0]
            self.success.append(0)
            dq = self.dq_c + self.ddq_c * DT  # extrapolated at constant acceleration
            ddq = self.ddq_c.copy()
            if m.lost_in_row >= MAX_LOST_IN_ROW:
                flags.append("communication_constraints_violation")
                print(f"[fci-emulator] {m.lost_in_row} periods in a row without a fresh command "
                      f"({m.ticks} into motion {m.index}; commands too late so far: "
                      f"{self.stats.get('stale', 0)}, emulator ticks re-based: "
                      f"{self.stats['rebased']})", file=sys.stderr, flush=True)
        else:
            m.lost_in_row = 0
            m.last_command_id = cmd[1]
            self.n_success -= self.success[0]
            self.success.append(1)
            dq, finished = cmd[2], cmd[3]
            ddq = (dq - self.dq_c) / DT
            if not np.all(np.isfinite(dq)):
                flags.append("joint_motion_generator_velocity_limits_violation")
            else:
                if np.any(np.abs(ddq) > A * tol):
                    flags.append("joint_motion_generator_velocity_discontinuity")
                if np.any(np.abs((ddq - self.ddq_c) / DT) > J * tol):
                    flags.append("joint_motion_generator_acceleration_discontinuity")
            if finished and np.abs(dq).max(initial=0.0) > FINISH_DQ_TOL:
                flags.append("joint_motion_generator_velocity_discontinuity")
        if np.any(np.abs(dq) > V * tol):
            flags.append("joint_motion_generator_velocity_limits_violation")
        if flags:
            self._reflex(flags)
            return False
        self.dq_c, self.ddq_c = dq.copy(), ddq
        self.robot.dq_d = self.dq_c.copy()
        if finished:
            self._end_motion(P.MoveStatus.SUCCESS)
            return False
        return True

    def _physics(self) -> None:
        self.robot._advance(self.dq_c)
        q = self.robot.d.qpos[:7]
        lim = self.limits
        if np.any(q < lim.position_min_rad) or np.any(q > lim.position_max_rad):
            self._reflex(["joint_position_limits_violation"])
        elif self._contact_over_threshold():
            self._reflex(["cartesian_reflex"])

    def _contact_over_threshold(self) -> bool:
        if not self.world.data.ncon:
            return False
        f = np.abs(self.world.contact_wrench())
        return bool(np.any(f > self.collision["upper_force"]))

    def _reflex(self, flags: list[str]) -> None:
        self.reflex_reason[:] = 0
        for name in dict.fromkeys(flags):
            self.reflex_reason[P.ERROR_INDEX[name]] = 1
        self.robot._brake()
        self.robot.dq_d = np.zeros(7)
        self.dq_c[:] = 0.0
        self.ddq_c[:] = 0.0
        self.robot_mode = P.RobotMode.REFLEX
        self._reflex_dirty = True
        self._end_motion(P.MoveStatus.REFLEX_ABORTED, keep_mode=True)
        print(f"[fci-emulator] reflex: {', '.join(flags)}", file=sys.stderr, flush=True)

    def _end_motion(self, status: int, keep_mode: bool = False) -> None:
        m = self.motion
        if m is not None and os.environ.get("PEGHOLE_FCI_VERBOSE"):
            print(f"[fci-emulator] motion {m.index} ended after {m.ticks} periods: "
                  f"{P.MoveStatus(status).name}", file=sys.stderr, flush=True)
        self.motion = None
        if not keep_mode:
            self.robot_mode = P.RobotMode.IDLE
        self.dq_c[:] = 0.0
        self.ddq_c[:] = 0.0
        self.robot.dq_d = np.zeros(7)
        if m is not None:
            self._respond(P.Command.MOVE, m.command_id, struct.pack("<B", int(status)))

    # ------------------------------------------------------------------ the state

    def _static_fields(self) -> None:
        """The fields that change only with a setter (written once per change, not per period)."""
        s = self.state
        F_T_EE = self.F_T_NE @ self.NE_T_EE
        self._F_T_EE = F_T_EE
        s["F_T_EE"], s["EE_T_K"] = F_T_EE.T.ravel(), self.EE_T_K.T.ravel()
        s["F_T_NE"], s["NE_T_EE"] = self.F_T_NE.T.ravel(), self.NE_T_EE.T.ravel()
        s["m_ee"], s["I_ee"], s["F_x_Cee"] = self.m_ee, self.I_ee, self.F_x_Cee
        s["m_load"], s["I_load"], s["F_x_Cload"] = self.m_load, self.I_load, self.F_x_Cload
        self._static_dirty = False

    def _send_state(self) -> None:
        if self.client is None:
            return
        idle = self.motion is None and not self._static_dirty and not self._reflex_dirty
        if idle and self._idle_bytes is not None and self._idle_key == self.robot_mode:
            # at rest nothing but the time changes: patch the message id into the cached bytes
            struct.pack_into("<Q", self._idle_bytes, 0, self.message_id)
            try:
                self.udp.sendto(self._idle_bytes, self.client)
            except OSError:
                pass
            return
        self._idle_bytes = None
        s = self.state
        if self._static_dirty:
            self._static_fields()
        d = self.robot.d
        q, dq = d.qpos[:7], d.qvel[:7]
        fid = self.robot.flange_id
        T = np.empty((4, 4))
        T[:3, :3] = d.xmat[fid].reshape(3, 3)
        T[:3, 3] = d.xpos[fid]
        T[3] = (0.0, 0.0, 0.0, 1.0)
        O_T_EE = (T @ self._F_T_EE).T.ravel()  # libfranka's matrices are column-major
        s["message_id"] = self.message_id
        s["O_T_EE"] = O_T_EE
        s["O_T_EE_d"] = O_T_EE
        s["O_T_EE_c"] = O_T_EE
        s["elbow"] = (q[2], -1.0 if q[3] < 0 else 1.0)
        s["tau_J"] = self.robot.tau_J
        s["q"] = q
        s["dq"] = dq
        s["theta"] = q
        s["dtheta"] = dq
        moving = self.motion is not None
        s["q_d"] = self.robot.q_d if moving else q
        s["dq_d"] = self.dq_c
        s["ddq_d"] = self.ddq_c
        s["motion_generator_mode"] = (P.MotionGeneratorMode.JOINT_VELOCITY if moving
                                      else P.MotionGeneratorMode.IDLE)
        s["controller_mode"] = (self.motion.controller_mode if self.motion is not None
                                else P.ControllerMode.JOINT_IMPEDANCE)
        if self._reflex_dirty:
            s["reflex_reason"] = self.reflex_reason
            s["errors"] = self.reflex_reason if self.robot_mode == P.RobotMode.REFLEX else 0
            self._reflex_dirty = False
        s["robot_mode"] = self.robot_mode
        s["control_command_success_rate"] = self.n_success / len(self.success)
        data = s.tobytes()
        if self.motion is None:
            self._idle_bytes, self._idle_key = bytearray(data), self.robot_mode
        try:
            self.udp.sendto(data, self.client)
        except OSError:
            pass

    # ------------------------------------------------------------------ TCP commands

    def _respond(self, command: int, command_id: int, payload: bytes) -> None:
        conn = self.tcp_conn
        if conn is None:
            return
        try:
            with self.tcp_send_lock:
                conn.sendall(P.header(command, command_id, len(payload)) + payload)
        except OSError:
            pass

    def _serve_commands(self) -> None:
        while not self.shutdown:
            conn, addr = self.tcp.accept()
            with self.lock:
                self.tcp_conn = conn
            try:
                self._handle_connection(conn, addr)
            except (OSError, ConnectionError, ValueError, struct.error) as exc:
                if not isinstance(exc, ConnectionError):
                    print(f"[fci-emulator] dropped the client: {exc}", file=sys.stderr, flush=True)
            finally:
                with self.lock:
                    if self.motion is not None:  # the client went away mid-motion
                        self._reflex(["communication_constraints_violation"])
                    self.client = None
                    self.tcp_conn = None
                conn.close()

    @staticmethod
    def _read(conn: socket.socket, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def _handle_connection(self, conn: socket.socket, addr) -> None:
        while True:
            command, cid, size = P.parse_header(self._read(conn, P.HEADER.itemsize))
            if not P.HEADER.itemsize <= size <= 4096:
                raise ValueError(f"bad message size {size}")  # not libfranka: hang up
            n_payload = size - P.HEADER.itemsize
            payload = self._read(conn, n_payload) if n_payload > 0 else b""
            with self.lock:
                reply = self._command(command, cid, payload, addr)
            if reply is not None:
                self._respond(command, cid, reply)

    def _command(self, command: int, cid: int, payload: bytes, addr) -> bytes | None:
        C = P.Command
        status = struct.pack("<B", P.SUCCESS)
        rejected = struct.pack("<B", P.COMMAND_NOT_POSSIBLE_REJECTED)
        invalid = struct.pack("<B", P.INVALID_ARGUMENT_REJECTED)
        if command == C.CONNECT:
            version, udp_port = struct.unpack("<HH", payload[:4])
            self.client_version = version
            if version != P.VERSION:
                return struct.pack("<BH", P.ConnectStatus.INCOMPATIBLE_LIBRARY_VERSION, P.VERSION)
            self.client = (addr[0], udp_port)
            print(f"[fci-emulator] client {addr[0]} connected: protocol version {version}",
                  file=sys.stderr, flush=True)
            return struct.pack("<BH", P.ConnectStatus.SUCCESS, P.VERSION)
        if command == C.MOVE:
            ctrl, gen = struct.unpack("<II", payload[:8])
            if self.motion is not None or self.robot_mode == P.RobotMode.REFLEX:
                return struct.pack("<B", P.MoveStatus.COMMAND_NOT_POSSIBLE_REJECTED)
            if gen != P.MoveGeneratorMode.JOINT_VELOCITY or ctrl not in (
                    P.MoveControllerMode.JOINT_IMPEDANCE, P.MoveControllerMode.CARTESIAN_IMPEDANCE):
                # this emulator implements the joint velocity generator with an internal controller
                return struct.pack("<B", P.MoveStatus.INVALID_ARGUMENT_REJECTED)
            self.n_motions += 1
            self.motion = Motion(self.n_motions, cid, int(ctrl),
                                 last_command_id=self.message_id - 1)
            self.robot_mode = P.RobotMode.MOVE
            self.dq_c[:] = 0.0
            self.ddq_c[:] = 0.0
            self.robot.q_d = self.robot.d.qpos[:7].copy()
            self.pending.clear()
            # libfranka's startMotion waits for kMotionStarted; the final status follows with
            # the same command id when the motion ends
            return struct.pack("<B", P.MoveStatus.MOTION_STARTED)
        if command == C.STOP_MOVE:
            if self.motion is not None:
                self.robot._brake()
                self._end_motion(P.MoveStatus.PREEMPTED)
            return status
        if command == C.AUTOMATIC_ERROR_RECOVERY:
            if self.motion is not None:
                return rejected
            self.robot_mode = P.RobotMode.IDLE
            self.reflex_reason[:] = 0
            self._reflex_dirty = True
            return status
        if command == C.GET_CARTESIAN_LIMIT:
            return status + bytes(8 * 19 + 1)
        if command == C.LOAD_MODEL_LIBRARY:
            return struct.pack("<B", 1)  # kError: no model library to serve
        if self.motion is not None:
            return rejected  # the setters are refused while a motion runs
        if command not in P.REQUEST_SIZE or len(payload) != P.REQUEST_SIZE[C(command)]:
            return invalid
        if command == C.SET_GUIDING_MODE:
            self.settings_log.append({"command": C(command).name, "values": list(payload)})
            return status
        values = np.frombuffer(payload, "<f8").copy()
        if not np.all(np.isfinite(values)):
            return invalid
        if command == C.SET_COLLISION_BEHAVIOR:
            # lower/upper torque (acceleration phase), lower/upper torque (nominal), then the
            # same four for the forces; the reflex acts on the nominal upper thresholds here
            if np.any(values < 0):
                return invalid
            self.collision = {"lower_torque": values[14:21], "upper_torque": values[21:28],
                              "lower_force": values[40:46], "upper_force": values[46:52]}
        elif command == C.SET_JOINT_IMPEDANCE:
            if np.any(values < 0):
                return invalid
            self.joint_impedance = values
        elif command == C.SET_NE_TO_EE:
            self.NE_T_EE = values.reshape(4, 4).T.copy()
        elif command == C.SET_EE_TO_K:
            self.EE_T_K = values.reshape(4, 4).T.copy()
        elif command == C.SET_LOAD:
            if values[0] < 0:
                return invalid
            self.m_load, self.F_x_Cload, self.I_load = float(values[0]), values[1:4], values[4:13]
        self.settings_log.append({"command": C(command).name, "values": values.tolist()})
        self._static_dirty = True
        return status

    # ------------------------------------------------------------------ the cell port

    def _serve_cell(self) -> None:
        while not self.shutdown:
            conn, _ = self.cell.accept()
            threading.Thread(target=self._cell_connection, args=(conn,), daemon=True).start()

    def _cell_connection(self, conn: socket.socket) -> None:
        from peghole_cli.recording.codec import encode_ground_truth, to_jsonable

        try:
            while True:
                (n,) = struct.unpack("<I", self._read(conn, 4))
                req = json.loads(self._read(conn, n))
                op = req.get("op")
                blob = b""
                with self.lock:
                    if op == "info":
                        reply = self.info()
                    elif op == "frame":
                        if self.motion is not None:
                            reply = {"error": "the camera is triggered while the arm is at rest"}
                        else:
                            frame = self.world.camera.capture()
                            h, w = frame.left.shape
                            reply = {"time_ns": int(self.message_id) * 1_000_000, "height": h,
                                     "width": w}
                            blob = frame.left.tobytes() + frame.right.tobytes()
                    elif op == "calibration":
                        cal = self.world.camera.device_calibration()
                        reply = to_jsonable({"left": asdict(cal.left), "right": asdict(cal.right),
                                             "R": cal.right_from_left.R_to_from,
                                             "t": cal.right_from_left.t_to_from_m})
                    elif op == "target":
                        self.world.place_calibration_target(bool(req.get("present")))
                        reply = {"ok": True}
                    elif op == "ground_truth":
                        reply = encode_ground_truth(self.world.ground_truth())
                    else:
                        reply = {"error": f"unknown op {op!r}"}
                head = json.dumps(to_jsonable(reply)).encode()
                conn.sendall(struct.pack("<II", len(head), len(blob)) + head + blob)
        except (OSError, ConnectionError, ValueError):
            conn.close()

    def _tick_percentiles(self) -> dict:
        if not self.tick_us:
            return {}
        t = np.array(self.tick_us)
        return {"tick_us_p50": float(np.percentile(t, 50)),
                "tick_us_p99": float(np.percentile(t, 99))}

    def info(self) -> dict:
        return {"protocol_version": P.VERSION, "client_protocol_version": self.client_version,
                "host": self.host, "motions": self.n_motions, "faults": asdict(self.faults),
                "stats": {**self.stats, **self._tick_percentiles()},
                "settings": self.settings_log[-12:],
                "robot_mode": P.RobotMode(self.robot_mode).name}


def _realtime_priority() -> None:
    """SCHED_FIFO for the 1 kHz thread where the OS allows it (as the robot's own loop has)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (AttributeError, OSError):
        pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="FCI (libfranka 0.9.2, protocol 5) emulator backed by "
                                             "MuJoCo")
    ap.add_argument("--config", required=True, help="peghole config (scene, camera, robot)")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to listen on")
    ap.add_argument("--cell-port", type=int, default=1339)
    ap.add_argument("--parent-pid", type=int, default=0, help="exit when this process is gone")
    for name, typ in (("latency-ms", float), ("loss", float), ("stall-ms", float),
                      ("stall-motion", int), ("stall-at-s", float), ("reflex", str),
                      ("reflex-motion", int), ("reflex-at-s", float), ("kill-motion", int),
                      ("kill-at-s", float), ("grace-ms", float), ("seed", int)):
        ap.add_argument(f"--{name}", type=typ, default=getattr(Faults, name.replace("-", "_")))
    args = ap.parse_args(argv)
    if not args.host.startswith("127."):
        print("error: the emulator listens on loopback addresses (127.0.0.0/8) only",
              file=sys.stderr)
        return 2
    if args.reflex and args.reflex not in P.ERROR_INDEX:
        print(f"error: --reflex {args.reflex!r} is not a libfranka error name", file=sys.stderr)
        return 2
    from peghole_cli.config import load_config

    config = load_config(args.config)
    faults = Faults(**{k: getattr(args, k) for k in Faults.__dataclass_fields__})
    try:
        emu = FciEmulator(config, args.host, faults, cell_port=args.cell_port)
    except OSError as exc:
        print(f"error: cannot listen on {args.host}: {exc}", file=sys.stderr)
        return 1
    emu.parent_pid = args.parent_pid
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    print("ready " + json.dumps({"host": args.host, "command_port": P.COMMAND_PORT,
                                 "state_port": P.STATE_PORT, "cell_port": args.cell_port,
                                 "pid": os.getpid()}), flush=True)
    emu.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
