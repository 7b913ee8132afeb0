"""The FCI emulator at the byte level: a hand-written protocol-5 client (not libfranka) checks the
robot-side rules the libfranka tests cannot reach directly -- version refusal, the reflex flags
of each limit, reflex mode refusing Move, recovery, the setters' effect on the state."""

from __future__ import annotations

import socket
import struct
import threading

import numpy as np
import pytest

from backends.libfranka_stub import fci_protocol as P
from backends.libfranka_stub.fci_emulator import Faults, FciEmulator
from tests.backend_contract import contract_config

HOST = "127.77.0.1"


@pytest.fixture(scope="module")
def emulator():
    emu = FciEmulator(contract_config(0, kind="libfranka_stub"), HOST, Faults(), cell_port=1339)
    t = threading.Thread(target=emu.run, daemon=True)
    t.start()
    yield emu
    emu.shutdown = True
    t.join(2)
    for s in (emu.tcp, emu.udp, emu.cell):
        s.close()


class Client:
    def __init__(self):
        self.tcp = socket.create_connection((HOST, P.COMMAND_PORT), timeout=5)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.settimeout(2)
        self.cid = 0

    def request(self, command, payload=b""):
        self.cid += 1
        self.tcp.sendall(P.header(command, self.cid, len(payload)) + payload)
        return self.cid

    def response(self):
        head = self.tcp.recv(P.HEADER.itemsize, socket.MSG_WAITALL)
        command, cid, size = P.parse_header(head)
        body = self.tcp.recv(size - P.HEADER.itemsize, socket.MSG_WAITALL) if size > 12 else b""
        return command, cid, body

    def state(self):
        """The newest state (older ones queued on the socket are dropped, as libfranka does)."""
        data, addr = self.udp.recvfrom(4096)
        self.udp.setblocking(False)
        try:
            while True:
                data, addr = self.udp.recvfrom(4096)
        except BlockingIOError:
            pass
        finally:
            self.udp.settimeout(2)
        assert len(data) == P.ROBOT_STATE.itemsize
        self.robot = addr
        return np.frombuffer(data, P.ROBOT_STATE, count=1)[0]

    def command(self, state, dq, finished=False):
        c = np.zeros((), P.ROBOT_COMMAND)
        c["message_id"] = state["message_id"]
        c["dq_c"] = dq
        c["motion_generation_finished"] = finished
        self.udp.sendto(c.tobytes(), self.robot)

    def close(self):
        self.tcp.close()
        self.udp.close()


def move_request():
    return struct.pack("<II", P.MoveControllerMode.JOINT_IMPEDANCE,
                       P.MoveGeneratorMode.JOINT_VELOCITY) + struct.pack("<6d", 10, 3.12, 2 * 3.12,
                                                                         10, 3.12, 2 * 3.12)


def test_protocol_5_session(emulator):
    c = Client()
    try:
        c.request(P.Command.CONNECT, struct.pack("<HH", 4, c.udp.getsockname()[1]))
        _, _, body = c.response()
        assert struct.unpack("<BH", body) == (P.ConnectStatus.INCOMPATIBLE_LIBRARY_VERSION, 5)
        c.request(P.Command.CONNECT, struct.pack("<HH", 5, c.udp.getsockname()[1]))
        assert struct.unpack("<BH", c.response()[2]) == (P.ConnectStatus.SUCCESS, 5)
        s1, s2 = c.state(), c.state()
        assert s2["message_id"] > s1["message_id"] and s2["robot_mode"] == P.RobotMode.IDLE

        load = struct.pack("<13d", 0.9, 0, 0, 0.06, *np.eye(3).ravel() * 1e-3)
        c.request(P.Command.SET_LOAD, load)
        assert c.response()[2] == bytes([P.SUCCESS])
        assert c.state()["m_load"] == pytest.approx(0.9)
        c.request(P.Command.SET_JOINT_IMPEDANCE, struct.pack("<7d", *([float("nan")] * 7)))
        assert c.response()[2] == bytes([P.INVALID_ARGUMENT_REJECTED])

        # a motion that accelerates too hard: libfranka's name for it, reflex mode
        move = c.request(P.Command.MOVE, move_request())
        assert c.response() == (P.Command.MOVE, move, bytes([P.MoveStatus.MOTION_STARTED]))
        s = c.state()
        for _ in range(500):  # answer each state (one may come too late on a busy machine)
            if s["robot_mode"] == P.RobotMode.REFLEX:
                break
            if s["motion_generator_mode"] == P.MotionGeneratorMode.JOINT_VELOCITY:
                c.command(s, [0, 0, 0, 0, 0, 0, 0.1])  # 100 rad/s^2 on joint 7 (limit 20)
            s = c.state()
        assert c.response() == (P.Command.MOVE, move, bytes([P.MoveStatus.REFLEX_ABORTED]))
        flags = [P.ERROR_NAMES[i] for i in np.flatnonzero(s["reflex_reason"])]
        assert "joint_motion_generator_velocity_discontinuity" in flags
        assert "joint_motion_generator_acceleration_discontinuity" in flags  # and the jerk
        assert s["robot_mode"] == P.RobotMode.REFLEX
        refused = c.request(P.Command.MOVE, move_request())
        assert c.response() == (P.Command.MOVE, refused,
                                bytes([P.MoveStatus.COMMAND_NOT_POSSIBLE_REJECTED]))
        c.request(P.Command.AUTOMATIC_ERROR_RECOVERY)
        assert c.response()[2] == bytes([P.SUCCESS])

        # a motion nobody answers: extrapolated, then communication_constraints_violation
        move = c.request(P.Command.MOVE, move_request())
        assert c.response()[2] == bytes([P.MoveStatus.MOTION_STARTED])
        assert c.response() == (P.Command.MOVE, move, bytes([P.MoveStatus.REFLEX_ABORTED]))
        s = c.state()
        while s["robot_mode"] != P.RobotMode.REFLEX:
            s = c.state()
        flags = [P.ERROR_NAMES[i] for i in np.flatnonzero(s["reflex_reason"])]
        assert flags == ["communication_constraints_violation"]
        assert s["control_command_success_rate"] <= 0.81
    finally:
        c.close()
