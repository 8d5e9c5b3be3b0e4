"""The ODOMETRY message PX4 v1.16's EKF2 fuses as external vision (pure: field values only).

Read from src/modules/mavlink/mavlink_receiver.cpp (handle_message_odometry) and ekf2 (EKF2.cpp
UpdateExtVisionSample):

* ``estimator_type`` MAV_ESTIMATOR_TYPE_VISION: VISION/VIO/UNKNOWN are published as
  ``vehicle_visual_odometry``, the topic EKF2 reads; MOCAP goes to ``vehicle_mocap_odometry``, which
  EKF2 ignores (only LPE and the Q estimator read it).
* ``frame_id`` MAV_FRAME_LOCAL_NED: the pose is NED with a fixed origin (POSE_FRAME_NED), so EKF2 uses
  it as the navigation frame's own north (no FRD heading alignment) once its yaw is aligned.
* ``child_frame_id`` MAV_FRAME_LOCAL_NED: PX4 takes it as the *velocity's* frame (VELOCITY_FRAME_NED).
* covariances: the diagonals PX4 reads are pose [0] [6] [11] (x y z), [15] [18] [20] (roll pitch yaw)
  and velocity [0] [6] [11]; EKF2 lower-bounds them by EKF2_EVP/EVA/EVV_NOISE (EKF2_EV_NOISE_MD 0).
  A first element NaN means "unknown" (MAVLink); used for the velocity when none is sent.
Used by ``ycable mocap-relay`` (real PX4 SIH) and by the plant as PX4's simulator (which sends it on the
simulator link; simulator_mavlink publishes it the same way).

* ``time_usec``: the sender's clock (here the relay host's CLOCK_MONOTONIC at the truth's arrival).
  PX4 maps it through the link's TIMESYNC only once that has converged; PX4 runs no TIMESYNC on the
  SIH link (a "custom" mode link streams nothing of its own), so there it stamps the sample on
  arrival, and EKF2_EV_DELAY must hold any latency added before sending.
* ``quality`` 1..100, compared with EKF2_EV_QMIN; ``reset_counter`` constant (the lab frame never jumps).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

from ground.mocap_config import MocapConfig


class LabSample(Protocol):
    """One pose and twist in the lab frame (``ycable.mocap.lab_frame.LabSample``, or the plant's truth)."""

    pos_ned_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    rates_rad_s: tuple[float, float, float]


MAV_FRAME_LOCAL_NED = 1
MAV_ESTIMATOR_TYPE_VISION = 2  # MAVLink: 0 unknown, 1 naive (PX4 then ignores the covariances), 2 vision
COVARIANCE_LEN = 21  # upper-right triangle of a 6x6, row-major
DIAGONAL = tuple(sum(6 - k for k in range(i)) for i in range(6))  # (0, 6, 11, 15, 18, 20)
NAN = float("nan")


def covariance(variances: tuple[float, ...]) -> list[float]:
    """The 21-element upper triangle with ``variances`` on the diagonal (up to 6), zeros elsewhere."""
    if len(variances) > 6:
        raise ValueError(f"at most 6 variances, got {len(variances)}")
    out = [0.0] * COVARIANCE_LEN
    for i, v in enumerate(variances):
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"variance {i} must be finite and >= 0, got {v}")
        out[DIAGONAL[i]] = v
    return out


def odometry_fields(sample: LabSample, time_usec: int, cfg: MocapConfig) -> dict[str, Any]:
    """The keyword arguments of pymavlink's ``odometry_send`` for one lab-frame sample."""
    if time_usec < 0:
        raise ValueError(f"time_usec must be >= 0, got {time_usec}")
    values = (*sample.pos_ned_m, *sample.q_wxyz, *sample.vel_ned_m_s, *sample.rates_rad_s)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite lab sample {sample}")
    pos_var, att_var = cfg.position_std_m**2, cfg.attitude_std_rad**2
    if cfg.send_velocity:
        vel = sample.vel_ned_m_s
        vel_cov = covariance((cfg.velocity_std_m_s**2,) * 3)
    else:
        vel = (NAN, NAN, NAN)
        vel_cov = [NAN] + [0.0] * (COVARIANCE_LEN - 1)
    return {
        "time_usec": int(time_usec),
        "frame_id": MAV_FRAME_LOCAL_NED,
        "child_frame_id": MAV_FRAME_LOCAL_NED,
        "x": sample.pos_ned_m[0],
        "y": sample.pos_ned_m[1],
        "z": sample.pos_ned_m[2],
        "q": list(sample.q_wxyz),
        "vx": vel[0],
        "vy": vel[1],
        "vz": vel[2],
        "rollspeed": sample.rates_rad_s[0],
        "pitchspeed": sample.rates_rad_s[1],
        "yawspeed": sample.rates_rad_s[2],
        "pose_covariance": covariance((pos_var, pos_var, pos_var, att_var, att_var, att_var)),
        "velocity_covariance": vel_cov,
        "reset_counter": 0,
        "estimator_type": MAV_ESTIMATOR_TYPE_VISION,
        "quality": cfg.quality,
    }
