"""Small per-step kernels of the plant (numba): a 1 kHz loop cannot afford a dozen numpy calls.

The joint friction is the controller model's own Gaz kernel (`peghole_cli.control._kernels`):
the plant and the model share one implementation of the equation.
"""

from __future__ import annotations

import numba
import numpy as np

from peghole_cli.control._kernels import gaz_friction as friction_torque

__all__ = ["accumulate_link_torque", "friction_torque", "negate_into", "velocity_change",
           "velocity_command", "warm_up"]

jit = numba.njit(cache=True)


@jit
def negate_into(src, dst):
    for i in range(src.shape[0]):
        dst[i] = -src[i]


@jit
def velocity_change(qvel, qvel0, inv_dt, out):
    for i in range(out.shape[0]):
        out[i] = (qvel[i] - qvel0[i]) * inv_dt


@jit
def accumulate_link_torque(Mddq, armature, ddq, bias, constraint, tau_f, with_friction, acc):
    """acc += M_link ddq + bias - constraint (+ tau_f): the link-side sensor torque (eq. 3)."""
    for i in range(acc.shape[0]):
        t = Mddq[i] - armature[i] * ddq[i] + bias[i] - constraint[i]
        if with_friction:
            t += tau_f[i]
        acc[i] += t


@jit
def velocity_command(dq_d, kp_over_kv, q_d, q, out):
    """Velocity-actuator command dq_d + K_p/K_v (q_d - q): adds the integral of the error."""
    for i in range(out.shape[0]):
        out[i] = dq_d[i] + kp_over_kv[i] * (q_d[i] - q[i])


def warm_up() -> None:
    """Compile (or load from cache) every kernel once."""
    z = np.zeros(7)
    o = np.zeros(7)
    friction_torque(z, z, z, z, o)
    negate_into(z, o)
    velocity_change(z, z, 1.0, o)
    accumulate_link_torque(z, z, z, z, z, z, False, o)
    velocity_command(z, z, z, z, o)
