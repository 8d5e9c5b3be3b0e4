"""Our airframe (configs/vehicle.toml) as ArduCopter parameters, for ArduCopter SITL flying the plant's JSON physics.

The same derivation as PX4's (:mod:`ground.px4_airframe`): a quad X in ArduCopter's motor order (the
plant's), thrust = k_f w_max^2 u^2 (MOT_THST_EXPO 1: ArduCopter's thrust curve (1 - e) u + e u^2), the hover
throttle of the vehicle with half the payload (MOT_THST_HOVER, learnt on from there: MOT_HOVER_LEARN 2),
the motor PWM range and the gripper servo of configs/ardupilot_sim.toml, the tilt limit of offboard.toml
(ANGLE_MAX, centidegrees). ArduCopter's attitude gains stay at their defaults (not tuned for this airframe).
"""

from __future__ import annotations

import math

from ground.ardupilot_sim_config import ArduPilotSimConfig
from ground.config import VehicleParams
from ground.offboard_config import OffboardConfig
from ground.px4_airframe import hover_thrust

FRAME_CLASS_QUAD = 1
FRAME_TYPE_X = 1
SERVO_FUNCTION_GRIPPER = 28
GRIP_TYPE_SERVO = 1


def ardupilot_airframe_params(
    vehicle: VehicleParams, sim: ArduPilotSimConfig, ocfg: OffboardConfig
) -> dict[str, float]:
    return {
        "FRAME_CLASS": FRAME_CLASS_QUAD,
        "FRAME_TYPE": FRAME_TYPE_X,
        "MOT_THST_EXPO": 1.0,
        "MOT_THST_HOVER": round(hover_thrust(vehicle), 4),
        "MOT_HOVER_LEARN": 2,
        "MOT_PWM_MIN": sim.pwm_min,
        "MOT_PWM_MAX": sim.pwm_max,
        "ANGLE_MAX": round(math.degrees(ocfg.tilt_max_rad) * 100.0),
        f"SERVO{sim.gripper_channel}_FUNCTION": SERVO_FUNCTION_GRIPPER,
        "GRIP_ENABLE": 1,
        "GRIP_TYPE": GRIP_TYPE_SERVO,
        "GRIP_GRAB": sim.grab_pwm,
        "GRIP_RELEASE": sim.release_pwm,
        "GRIP_NEUTRAL": round(0.5 * (sim.grab_pwm + sim.release_pwm)),
    }
