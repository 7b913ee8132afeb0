"""The Panda's 1 kHz joint-velocity loop as the simulated backends emulate it (shared by all).

A subclass supplies the physics: ``read_once()``, ``_advance(dq_d)`` (one 1 ms control period
of the emulated internal velocity loop), ``_brake()`` (stop the arm where it is) and
``_measured_q()``; and the attributes ``checker`` (JointLimitChecker), ``reflex_force_N`` and
``_contact_force_N`` (a callable or None).  This class owns the libfranka semantics: the
callback's first period is 0 s, each command passes the limit check before it is applied, a
violation, a joint leaving the Panda's position range (``joint_position_limits_violation``: the
URDF's ranges, where the simulated joint stops sit, are wider), a contact reflex or ``stop()``
aborts with a `ControlException` carrying the last
states, and reflex mode refuses motions until ``automatic_error_recovery()``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from peghole_cli.interfaces import (
    CONTROL_PERIOD_S,
    CommandException,
    ControlCallback,
    ControlException,
    RobotMode,
    RobotState,
)
from peghole_cli.limits import JointLimitChecker


class SimulatedPandaLoop:
    mode: RobotMode
    dq_d: np.ndarray
    q_d: np.ndarray
    _log: deque
    # set by the subclass
    checker: JointLimitChecker
    reflex_force_N: float
    _contact_force_N: Callable[[], float] | None

    def _init_loop(self, log_size: int = 50) -> None:
        self.mode = RobotMode.IDLE
        self.dq_d = np.zeros(7)
        self._log = deque(maxlen=log_size)
        self._stop_requested = False

    # the physics, supplied by the backend ------------------------------------------------

    def read_once(self) -> RobotState:
        raise NotImplementedError

    def _advance(self, dq_d: np.ndarray) -> None:
        raise NotImplementedError

    def _brake(self) -> None:
        raise NotImplementedError

    def _measured_q(self) -> np.ndarray:
        raise NotImplementedError

    # the loop -----------------------------------------------------------------------------

    def _abort(self, reason: str, message: str) -> ControlException:
        self.mode = RobotMode.REFLEX
        self._brake()  # the brakes engage
        self.dq_d = np.zeros(7)
        return ControlException(reason, message, tuple(self._log))

    def _check_position_limits(self, q: np.ndarray) -> None:
        lim = self.checker.limits
        if lim.position_min_rad is None or lim.position_max_rad is None:
            return
        low, high = q < lim.position_min_rad, q > lim.position_max_rad
        if low.any() or high.any():
            j = int(np.argmax(low | high))
            bound = lim.position_min_rad[j] if low[j] else lim.position_max_rad[j]
            raise self._abort("joint_position_limits_violation",
                              f"joint {j + 1} at {q[j]:.4f} rad, beyond its limit {bound:.4f} rad")

    def _check_reflex(self) -> None:
        if self._contact_force_N is None or self.reflex_force_N <= 0:
            return
        f = self._contact_force_N()
        if f > self.reflex_force_N:
            raise self._abort("cartesian_reflex",
                              f"contact force {f:.1f} N above the reflex threshold "
                              f"{self.reflex_force_N:.1f} N")

    def control_joint_velocities(self, callback: ControlCallback) -> RobotState:
        if self.mode == RobotMode.REFLEX:
            raise CommandException("the robot is in reflex mode: call automatic_error_recovery()")
        self._stop_requested = False
        self.checker.reset(self.dq_d)
        self.q_d = self._measured_q()
        self.mode = RobotMode.MOVE
        state, period = self.read_once(), 0.0
        while True:
            self._log.append(state)
            cmd = callback(state, period)
            if self._stop_requested:
                raise self._abort("motion_aborted_by_stop", "stop() was called during the motion")
            try:
                self.checker.check(cmd.dq)
            except ControlException as exc:
                raise self._abort(exc.reason, exc.message) from None
            self.dq_d = np.asarray(cmd.dq, dtype=float).copy()
            self._advance(self.dq_d)
            self._check_reflex()
            state, period = self.read_once(), CONTROL_PERIOD_S
            self._check_position_limits(state.q)
            if cmd.motion_finished:
                break
        self.mode = RobotMode.IDLE
        state = self.read_once()
        self._log.append(state)
        return state

    def stop(self) -> None:
        """Preempt a running motion (it ends with a `ControlException`); no-op when idle."""
        if self.mode == RobotMode.MOVE:
            self._stop_requested = True

    def automatic_error_recovery(self) -> None:
        if self.mode == RobotMode.REFLEX:
            self.mode = RobotMode.IDLE
            self.dq_d = np.zeros(7)
            self.checker.reset(self.dq_d)
