"""Rigid-body kinematics shared by the plant and the flight stack: one copy of (4) and (6).

Compiled functions on scalars and small arrays, so the plant's RK4 kernel and the flight stack's
measurement path call the same code.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def rot_body_to_ned(phi: float, theta: float, psi: float, R: np.ndarray) -> None:
    """R_B^I of (4) for ZYX Euler angles, written into R (3x3)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    R[0, 0] = ct * cp
    R[0, 1] = sf * st * cp - sp * cf
    R[0, 2] = cf * st * cp + sp * sf
    R[1, 0] = ct * sp
    R[1, 1] = sf * st * sp + cp * cf
    R[1, 2] = cf * st * sp - cp * sf
    R[2, 0] = -st
    R[2, 1] = ct * sf
    R[2, 2] = ct * cf


@njit(cache=True)
def euler_rates(phi: float, theta: float, p: float, q: float, r: float) -> tuple[float, float, float]:
    """ZYX Euler-angle rates (phi', theta', psi') from body rates (p, q, r), (6)."""
    sf, cf = math.sin(phi), math.cos(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    return p + tt * (q * sf + r * cf), q * cf - r * sf, (q * sf + r * cf) / ct


def quat_from_euler(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles -> unit quaternion (w, x, y, z), body to NED (MAVLink's order)."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Quaternion (w, x, y, z), body to NED, normalised here -> ZYX Euler angles (phi, theta, psi)."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    phi = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return phi, theta, psi
