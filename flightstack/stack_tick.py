"""One flight-stack tick as compiled functions over three flat buffers: state, gains and counters.

:class:`flightstack.vehicle.FlightStack` keeps everything a tick reads or writes in these buffers (its
array attributes are views into them, its counters and flags properties over the counter buffer), so a
tick is one compiled call however it is driven: ``FlightStack.step`` (the SITL process, once per HIL
tick, and the reference per-tick in-process path) and the compiled in-process loop
(:mod:`ycable.harness.sim_loop`) call the same :func:`ingest` and :func:`tick_body`; ``position_step``
(``ycable offboard``) calls the same :func:`position_terms` and :func:`position_convert`. The law itself
is :mod:`flightstack.laws`, called here in the order and with the operations the flight stack always
used, so a run is bit for bit the run of the Python scheduler it replaced.

What stays outside: the peer link and the reference source (objects: the caller samples the reference
and hands in the peer's packet, already validated), the lag-aware UDE's autopilot model (offboard only),
publishing and logging (the functions return EV_* flags saying what happened).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flightstack import laws
from ground.kernel_cache import invalidate_on_change
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CH_Z

# --- the state buffer (float64): offsets of each array, in the order FlightStack lays them out ---
S_UDE_XI_INT = 0  # 4: the xi UDE integral of u_t + u_c (54)
S_UDE_XI_RATE0 = S_UDE_XI_INT + 4  # 4: xi'(0)
S_UDE_ETA_INT = S_UDE_XI_RATE0 + 4  # 2
S_UDE_ETA_RATE0 = S_UDE_ETA_INT + 2  # 2
S_CMD_FILTER = S_UDE_ETA_RATE0 + 2  # 2 x 2: Remark 3's filter state per eta channel
S_LSO = S_CMD_FILTER + 4  # 2: psi_1, psi_1' estimates (38)
S_HOLD_XI = S_LSO + 2  # 4: vehicle 2's hold position
S_XI = S_HOLD_XI + 4  # 4
S_XI_DOT = S_XI + 4  # 4
S_EULER_DOT = S_XI_DOT + 4  # 3
S_XI_D = S_EULER_DOT + 3  # 4
S_XI_D_DOT = S_XI_D + 4  # 4
S_U_D = S_XI_D_DOT + 4  # 4
S_OFFSET = S_U_D + 4  # 3 x 4: Delta, Delta', Delta''
S_U_T = S_OFFSET + 12  # 4
S_U_C = S_U_T + 4  # 4
S_F_HAT_XI = S_U_C + 4  # 4
S_U_XI = S_F_HAT_XI + 4  # 4
S_CONV = S_U_XI + 4  # 3: F, phi_d, theta_d
S_ETA_REF = S_CONV + 3  # 3 x 2: filtered eta_d, eta_d', eta_d''
S_U_T_ETA = S_ETA_REF + 6  # 2
S_F_HAT_ETA = S_U_T_ETA + 2  # 2
S_U_ETA = S_F_HAT_ETA + 2  # 2
S_WRENCH = S_U_ETA + 2  # 4
S_MOTORS = S_WRENCH + 4  # 4
S_FORMATION_SIZE = S_MOTORS + 4  # 3: L_d, L_d', L_d''
S_ETA = S_FORMATION_SIZE + 3  # 2
S_ETA_DOT = S_ETA + 2  # 2
S_EULER = S_ETA_DOT + 2  # 3: the last accepted measurement's Euler angles (the conversion's attitude)
S_UDE_XI_MASK = S_EULER + 3  # 4: 0 for a channel the autopilot closes
S_ZERO4 = S_UDE_XI_MASK + 4  # 4: zeros (vehicle 2's hold: no feedforward, no reference rate)
S_SIZE = S_ZERO4 + 4

# --- the gain buffer (float64): what apply_gains and the airframe set ---
P_KP_XI = 0  # 4
P_KD_XI = P_KP_XI + 4  # 4
P_ALPHA = P_KD_XI + 4  # 4
P_BETA = P_ALPHA + 4  # 4
P_KP_ETA = P_BETA + 4  # 2
P_KD_ETA = P_KP_ETA + 2  # 2
P_T_XI = P_KD_ETA + 2  # 4
P_T_ETA = P_T_XI + 4  # 2
P_FILT_AD = P_T_ETA + 2  # 2 x 2
P_FILT_BD = P_FILT_AD + 4  # 2
P_LSO_AD = P_FILT_BD + 2  # 2 x 2
P_LSO_BD = P_LSO_AD + 4  # 2 x 2
P_INERTIA = P_LSO_BD + 4  # 3
P_ALLOC_INV = P_INERTIA + 3  # 4 x 4
P_THRUST_MIN = P_ALLOC_INV + 16
P_THRUST_MAX = P_THRUST_MIN + 1
P_MAX_TILT = P_THRUST_MAX + 1
P_FILT_W2 = P_MAX_TILT + 1
P_FILT_2ZW = P_FILT_W2 + 1
P_MASS = P_FILT_2ZW + 1
P_G = P_MASS + 1
P_ROTOR_THRUST_MAX = P_G + 1
P_DT_ATT = P_ROTOR_THRUST_MAX + 1
P_DT_POS = P_DT_ATT + 1
P_SIZE = P_DT_POS + 1

# --- the counter buffer (int64) ---
N_TICK = 0
N_RATIO = 1  # attitude ticks per position tick
N_VEHICLE = 2  # 1 or 2
N_UDE_ON = 3
N_UDE_MASKED = 4  # some xi channel has no UDE (S_UDE_XI_MASK)
N_IDEAL = 5  # the ideal rotor model
N_HOLDING = 6
N_LSO_READY = 7
N_PEER_MISSING = 8
N_NAN_REJECTS = 9
N_CONV_FLAGS = 10  # the last position tick's laws.CONV_* flags
N_LIM_THRUST = 11  # LimitCounts, in its field order
N_LIM_TILT = 12
N_LIM_COLLECTIVE = 13
N_LIM_ROLL_PITCH = 14
N_LIM_YAW = 15
N_SIZE = 16

# what a tick did, for the caller to publish or log (the law's state already holds the values to log)
EV_POSITION = 1  # a position tick ran: publish its packet
EV_HOLD_STARTED = 2  # vehicle 2 lost vehicle 1's packet and holds hold_xi
EV_HOLD_ENDED = 4  # vehicle 2 has vehicle 1's packet again
EV_MIX_REFUSED = 8  # a non-finite wrench: motors held, counted in N_NAN_REJECTS
EV_MEAS_REJECTED = 16  # a non-finite measurement (the in-process loop's tick; FlightStack.step checks it itself)

XI_CHANNELS = (CH_YAW, CH_X, CH_Y, CH_Z)  # xi = [psi, x, y, z] from the reference's channels


@njit(cache=True)
def ingest(s: np.ndarray, pos: np.ndarray, vel: np.ndarray, euler: np.ndarray, omega: np.ndarray) -> bool:
    """laws.ingest into the state buffer, and the Euler angles kept for the conversion; False (nothing
    written) for a non-finite measurement."""
    if not laws.ingest(pos, vel, euler, omega, s[S_XI : S_XI + 4], s[S_XI_DOT : S_XI_DOT + 4], s[S_ETA : S_ETA + 2],
                       s[S_ETA_DOT : S_ETA_DOT + 2], s[S_EULER_DOT : S_EULER_DOT + 3]):  # fmt: skip
        return False
    for k in range(3):
        s[S_EULER + k] = euler[k]
    return True


@njit(cache=True)
def _leader_terms(s: np.ndarray, p: np.ndarray, ref: np.ndarray, peer_ok: bool, peer_xi: np.ndarray,
                  peer_xi_dot: np.ndarray) -> None:  # fmt: skip
    """Vehicle 1: global reference (29)-(31) from ``ref`` (5, 3), tracking (42), cooperation (46)."""
    xi_d, xi_d_dot, u_d = s[S_XI_D : S_XI_D + 4], s[S_XI_D_DOT : S_XI_D_DOT + 4], s[S_U_D : S_U_D + 4]
    for col in range(4):
        ch = XI_CHANNELS[col]
        xi_d[col] = ref[ch, 0]
        xi_d_dot[col] = ref[ch, 1]
        u_d[col] = ref[ch, 2]
    for j in range(3):
        s[S_FORMATION_SIZE + j] = ref[CH_L, j]
    offset = s[S_OFFSET : S_OFFSET + 12].reshape((3, 4))
    laws.formation_offset(ref[CH_L, 0], ref[CH_L, 1], ref[CH_L, 2], ref[CH_YAW, 0], ref[CH_YAW, 1], ref[CH_YAW, 2],
                          offset)  # fmt: skip
    xi, xi_dot = s[S_XI : S_XI + 4], s[S_XI_DOT : S_XI_DOT + 4]
    laws.tracking_term(u_d, xi_d, xi_d_dot, xi, xi_dot, p[P_KP_XI : P_KP_XI + 4], p[P_KD_XI : P_KD_XI + 4],
                       s[S_U_T : S_U_T + 4])  # fmt: skip
    u_c = s[S_U_C : S_U_C + 4]
    if not peer_ok:
        u_c[:] = 0.0
    else:
        laws.cooperative_term(peer_xi, peer_xi_dot, xi, xi_dot, offset, -1.0, p[P_ALPHA : P_ALPHA + 4],
                              p[P_BETA : P_BETA + 4], u_c)  # fmt: skip


@njit(cache=True)
def _follower_terms(s: np.ndarray, p: np.ndarray, n: np.ndarray, peer_ok: bool, peer_xi: np.ndarray,
                    peer_xi_dot: np.ndarray, peer_u_t: np.ndarray, peer_size: np.ndarray) -> int:  # fmt: skip
    """Vehicle 2: LSO (38), guidance law (34)-(37), tracking (44), cooperation (47); without vehicle 1's
    packet it holds hold_xi. Returns EV_HOLD_STARTED / EV_HOLD_ENDED when the hold begins or ends."""
    xi, xi_dot = s[S_XI : S_XI + 4], s[S_XI_DOT : S_XI_DOT + 4]
    xi_d, xi_d_dot = s[S_XI_D : S_XI_D + 4], s[S_XI_D_DOT : S_XI_D_DOT + 4]
    hold_xi, u_t, u_c = s[S_HOLD_XI : S_HOLD_XI + 4], s[S_U_T : S_U_T + 4], s[S_U_C : S_U_C + 4]
    flags = 0
    if not peer_ok:
        if n[N_HOLDING] == 0:
            n[N_HOLDING] = 1
            hold_xi[:] = xi
            flags = EV_HOLD_STARTED
        xi_d[:] = hold_xi
        xi_d_dot[:] = 0.0
        zero4 = s[S_ZERO4 : S_ZERO4 + 4]
        laws.tracking_term(zero4, hold_xi, zero4, xi, xi_dot, p[P_KP_XI : P_KP_XI + 4], p[P_KD_XI : P_KD_XI + 4], u_t)
        u_c[:] = 0.0
        return flags
    if n[N_HOLDING] != 0:
        n[N_HOLDING] = 0
        flags = EV_HOLD_ENDED
    psi1 = peer_xi[0]
    u1_psi = peer_u_t[0]
    lso = s[S_LSO : S_LSO + 2]
    if n[N_LSO_READY] == 0:
        lso[0], lso[1] = psi1, peer_xi_dot[0]
        n[N_LSO_READY] = 1
    # keep the estimate unwrapped next to psi_1 so the innovation is the wrapped error
    lso[0] = psi1 - laws.wrap_pi(psi1 - lso[0])
    z0, z1 = lso[0], lso[1]
    ad, bd = p[P_LSO_AD : P_LSO_AD + 4].reshape((2, 2)), p[P_LSO_BD : P_LSO_BD + 4].reshape((2, 2))
    lso[0] = ad[0, 0] * z0 + ad[0, 1] * z1 + bd[0, 0] * psi1 + bd[0, 1] * u1_psi
    lso[1] = ad[1, 0] * z0 + ad[1, 1] * z1 + bd[1, 0] * psi1 + bd[1, 1] * u1_psi
    for j in range(3):
        s[S_FORMATION_SIZE + j] = peer_size[j]
    offset = s[S_OFFSET : S_OFFSET + 12].reshape((3, 4))
    # (35)-(37): psi_1 stands in for delta_d, the LSO for psi_1', u_1t^psi for psi_1''
    laws.formation_offset(peer_size[0], peer_size[1], peer_size[2], psi1, lso[1], u1_psi, offset)
    # (34) local reference, kept for telemetry; (44) u_2t = xi_2d*'' = u_1t + Delta_2''
    for k in range(4):
        xi_d[k] = peer_xi[k] + offset[0, k]
        xi_d_dot[k] = peer_xi_dot[k] + offset[1, k]
        u_t[k] = peer_u_t[k] + offset[2, k]
    laws.cooperative_term(peer_xi, peer_xi_dot, xi, xi_dot, offset, 1.0, p[P_ALPHA : P_ALPHA + 4],
                          p[P_BETA : P_BETA + 4], u_c)  # fmt: skip
    return flags


@njit(cache=True)
def position_terms(s: np.ndarray, p: np.ndarray, n: np.ndarray, ref: np.ndarray, peer_ok: bool, peer_xi: np.ndarray,
                   peer_xi_dot: np.ndarray, peer_u_t: np.ndarray, peer_size: np.ndarray) -> int:  # fmt: skip
    """A position tick up to the robust input: the vehicle's terms (``ref``: vehicle 1's reference sample,
    ignored by vehicle 2; the peer's packet of the previous tick, ``peer_ok`` False if there is none valid),
    then (54) and (39) with the masked channels' estimates zeroed. Returns EV_HOLD_* flags."""
    if not peer_ok:
        n[N_PEER_MISSING] += 1
    if n[N_VEHICLE] == 1:
        _leader_terms(s, p, ref, peer_ok, peer_xi, peer_xi_dot)
        flags = 0
    else:
        flags = _follower_terms(s, p, n, peer_ok, peer_xi, peer_xi_dot, peer_u_t, peer_size)
    u_t, u_c = s[S_U_T : S_U_T + 4], s[S_U_C : S_U_C + 4]
    f_hat, u_xi = s[S_F_HAT_XI : S_F_HAT_XI + 4], s[S_U_XI : S_U_XI + 4]
    laws.robust_input(n[N_UDE_ON] != 0, s[S_XI_DOT : S_XI_DOT + 4], s[S_UDE_XI_RATE0 : S_UDE_XI_RATE0 + 4],
                      s[S_UDE_XI_INT : S_UDE_XI_INT + 4], p[P_T_XI : P_T_XI + 4], p[P_DT_POS], u_t, u_c, f_hat,
                      u_xi)  # fmt: skip
    if n[N_UDE_MASKED] != 0:
        for k in range(4):
            f_hat[k] *= s[S_UDE_XI_MASK + k]
        for k in range(4):
            u_xi[k] = (u_t[k] + u_c[k]) - f_hat[k]
    return flags


@njit(cache=True)
def position_convert(s: np.ndarray, p: np.ndarray, n: np.ndarray) -> int:
    """The rest of a position tick: command conversion (55)-(58) into conv, its limits counted; returns
    the laws.CONV_* flags."""
    u_xi, euler, conv = s[S_U_XI : S_U_XI + 4], s[S_EULER : S_EULER + 3], s[S_CONV : S_CONV + 3]
    flags = laws.command_conversion(
        u_xi, euler, p[P_MASS], p[P_G], p[P_THRUST_MIN], p[P_THRUST_MAX], p[P_MAX_TILT], conv
    )
    n[N_CONV_FLAGS] = flags
    n[N_LIM_THRUST] += (flags & laws.CONV_THRUST_LIMITED) != 0
    n[N_LIM_TILT] += (flags & laws.CONV_TILT_LIMITED) != 0
    return flags


@njit(cache=True)
def attitude_tick(s: np.ndarray, p: np.ndarray, n: np.ndarray) -> int:
    """(43)/(45) with Remark 3's filtered derivatives, UDE (40), tau = J u (26), mixer; the mixer's
    reductions counted. Returns EV_MIX_REFUSED for a non-finite wrench (the motors held, a reject)."""
    conv = s[S_CONV : S_CONV + 3]
    mix = laws.attitude_step(
        s[S_CMD_FILTER : S_CMD_FILTER + 4].reshape((2, 2)), conv[1:], p[P_FILT_AD : P_FILT_AD + 4].reshape((2, 2)),
        p[P_FILT_BD : P_FILT_BD + 2], p[P_FILT_W2], p[P_FILT_2ZW],
        s[S_ETA : S_ETA + 2], s[S_ETA_DOT : S_ETA_DOT + 2], p[P_KP_ETA : P_KP_ETA + 2], p[P_KD_ETA : P_KD_ETA + 2],
        n[N_UDE_ON] != 0, s[S_UDE_ETA_RATE0 : S_UDE_ETA_RATE0 + 2], s[S_UDE_ETA_INT : S_UDE_ETA_INT + 2],
        p[P_T_ETA : P_T_ETA + 2], p[P_DT_ATT],
        conv[0], s[S_U_XI], p[P_INERTIA : P_INERTIA + 3], p[P_ALLOC_INV : P_ALLOC_INV + 16].reshape((4, 4)),
        p[P_ROTOR_THRUST_MAX], n[N_IDEAL] != 0,
        s[S_ETA_REF : S_ETA_REF + 6].reshape((3, 2)), s[S_U_T_ETA : S_U_T_ETA + 2], s[S_F_HAT_ETA : S_F_HAT_ETA + 2],
        s[S_U_ETA : S_U_ETA + 2], s[S_WRENCH : S_WRENCH + 4], s[S_MOTORS : S_MOTORS + 4],
    )  # fmt: skip
    if mix & laws.MIX_REFUSED:
        n[N_NAN_REJECTS] += 1
        return EV_MIX_REFUSED
    n[N_LIM_COLLECTIVE] += (mix & laws.MIX_COLLECTIVE_REDUCED) != 0
    n[N_LIM_ROLL_PITCH] += (mix & laws.MIX_ROLL_PITCH_REDUCED) != 0
    n[N_LIM_YAW] += (mix & laws.MIX_YAW_REDUCED) != 0
    return 0


@njit(cache=True)
def tick_body(s: np.ndarray, p: np.ndarray, n: np.ndarray, ref: np.ndarray, peer_ok: bool, peer_xi: np.ndarray,
              peer_xi_dot: np.ndarray, peer_u_t: np.ndarray, peer_size: np.ndarray) -> int:  # fmt: skip
    """One attitude tick after an accepted measurement (:func:`ingest`): every N_RATIO-th tick first the
    position tick (its inputs as in :func:`position_terms`), then the attitude tick; the tick count
    advances. Returns the EV_* flags (EV_POSITION: the caller publishes this position tick's packet)."""
    flags = 0
    if n[N_TICK] % n[N_RATIO] == 0:
        flags = EV_POSITION | position_terms(s, p, n, ref, peer_ok, peer_xi, peer_xi_dot, peer_u_t, peer_size)
        position_convert(s, p, n)
    flags |= attitude_tick(s, p, n)
    n[N_TICK] += 1
    return flags


@njit(cache=True)
def log_row(s: np.ndarray, out: np.ndarray) -> None:
    """One stack row of :mod:`ground.log_rows`: thrust command, the six UDE estimates, xi_d, L_d."""
    out[0] = s[S_CONV]
    for k in range(4):
        out[1 + k] = s[S_F_HAT_XI + k]
        out[7 + k] = s[S_XI_D + k]
    out[5] = s[S_F_HAT_ETA]
    out[6] = s[S_F_HAT_ETA + 1]
    out[11] = s[S_FORMATION_SIZE]


invalidate_on_change(__name__)  # the njit functions above compile in other modules: see ground.kernel_cache
