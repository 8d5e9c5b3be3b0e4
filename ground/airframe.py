"""Quad-X airframe geometry in PX4's motor order, shared by the plant and the mixer.

PX4 quad-X: motor 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW).
Body frame FRD (x forward, y right, z down). A CCW rotor's drag torque yaws the body clockwise
seen from above, i.e. +z in FRD.
"""

from __future__ import annotations

import math

import numpy as np

from ground.config import RotorParams

MOTOR_DIR_X = np.array([1.0, -1.0, 1.0, -1.0]) / math.sqrt(2.0)  # unit arm direction, forward part
MOTOR_DIR_Y = np.array([1.0, -1.0, -1.0, 1.0]) / math.sqrt(2.0)  # right part
MOTOR_YAW_SIGN = np.array([1.0, 1.0, -1.0, -1.0])  # sign of each rotor's yaw drag torque
# Table 1: Omega = -w_a - w_b + w_c + w_d, with a, b the CCW pair (angular momentum along -z_B)
MOTOR_SPIN_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])


def allocation_matrix(rotor: RotorParams) -> np.ndarray:
    """A with [F, tau_x, tau_y, tau_z] = A @ rotor_thrusts (thrust along -z_B, so tau = r x F)."""
    a = rotor.arm_length_m
    return np.vstack(
        [
            np.ones(4),
            -a * MOTOR_DIR_Y,
            a * MOTOR_DIR_X,
            MOTOR_YAW_SIGN * rotor.torque_coeff / rotor.thrust_coeff,
        ]
    )
