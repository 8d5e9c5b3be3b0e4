"""The per-channel arrays and discretised filters the laws take, derived once from the configs.

``FlightStack`` and the simulated PX4 vehicle's onboard controller (``sim_plant.px4_vehicle``) run the
same laws of :mod:`flightstack.laws`; both get their constants here, so a gain means the same in each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ground.airframe import allocation_matrix
from ground.config import ETA_CHANNELS, XI_CHANNELS, Gains, VehicleParams


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of x' = a x + b u."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    e = scipy.linalg.expm(big * dt)
    return e[:n, :n].copy(), e[:n, n:].copy()


def second_order_zoh(w_rad_s: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH of y'' = w^2 (u - y) - 2 zeta w y' with state (y, y'): (A_d, b_d) with b_d a vector.

    Remark 3's command filter and the autopilot's attitude response (flightstack.autopilot_response)."""
    ad, bd = zoh(np.array([[0.0, 1.0], [-w_rad_s * w_rad_s, -2 * zeta * w_rad_s]]),
                 np.array([[0.0], [w_rad_s * w_rad_s]]), dt)  # fmt: skip
    return ad, bd[:, 0].copy()


@dataclass(frozen=True)
class LoopGains:
    """Table 3 as arrays (xi: psi, x, y, z; eta: phi, theta), limits in SI units, the command filter."""

    kp_xi: np.ndarray
    kd_xi: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    kp_eta: np.ndarray
    kd_eta: np.ndarray
    t_xi: np.ndarray  # UDE time constants T = epsilon T* (59)
    t_eta: np.ndarray
    thrust_min_n: float
    thrust_max_n: float
    max_tilt_rad: float
    filt_w2: float  # Remark 3's command filter: w^2, 2 zeta w, and its ZOH at the attitude period
    filt_2zw: float
    filt_ad: np.ndarray
    filt_bd: np.ndarray


def loop_gains(gains: Gains, vehicle: VehicleParams, dt_att_s: float) -> LoopGains:
    ch = gains.channels
    w, z = gains.att_ref_freq_rad_s, gains.att_ref_damping
    ad, bd = second_order_zoh(w, z, dt_att_s)
    return LoopGains(
        kp_xi=np.array([ch[c].kp for c in XI_CHANNELS]),
        kd_xi=np.array([ch[c].kd for c in XI_CHANNELS]),
        alpha=np.array([ch[c].alpha for c in XI_CHANNELS]),
        beta=np.array([ch[c].beta for c in XI_CHANNELS]),
        kp_eta=np.array([ch[c].kp for c in ETA_CHANNELS]),
        kd_eta=np.array([ch[c].kd for c in ETA_CHANNELS]),
        t_xi=np.array([gains.ude_time_constant(c) for c in XI_CHANNELS]),
        t_eta=np.array([gains.ude_time_constant(c) for c in ETA_CHANNELS]),
        thrust_min_n=gains.min_thrust_ratio * vehicle.max_thrust_n,
        thrust_max_n=gains.max_thrust_ratio * vehicle.max_thrust_n,
        max_tilt_rad=gains.max_tilt_rad,
        filt_w2=w * w,
        filt_2zw=2.0 * z * w,
        filt_ad=ad,
        filt_bd=bd,
    )


@dataclass(frozen=True)
class Airframe:
    """What the attitude loop and the mixer need of the vehicle."""

    mass_kg: float
    gravity_m_s2: float
    inertia: np.ndarray
    alloc_inv: np.ndarray
    rotor_thrust_max_n: float
    ideal: bool

    @classmethod
    def of(cls, vehicle: VehicleParams) -> Airframe:
        return cls(vehicle.mass_kg, vehicle.gravity_m_s2, np.array(vehicle.inertia_kg_m2, dtype=float),
                   np.linalg.inv(allocation_matrix(vehicle.rotor)), vehicle.rotor.max_rotor_thrust_n,
                   vehicle.rotor.ideal)  # fmt: skip
