"""The layout of every run's records, shared by the plant, the flight stacks and every harness.

* A **plant row** (``PLANT_ROW`` floats): simulated time, the ``TRUTH_SIZE`` ground-truth values
  ``sim_plant.dynamics.truth_row`` writes (pos1, pos2, euler1, euler2, vel1, vel2 NED, alpha, beta,
  T_p, payload position, L, each vehicle's true translational disturbance), the slack flag.
* A **stack row** (``STACK_ROW`` floats): a flight stack's thrust command, its six UDE estimates
  (psi, x, y, z, phi, theta), the reference xi_d it used (vehicle 1: the global one) and L_d.
* ``COLUMNS``: the run table (``timeseries.csv``) built from both; names carry frames and units.

The plant and the flight stacks fill their rows (``Plant.log_row``, ``FlightStack.log_row``); the
harnesses store them and assemble the table. One definition, so the in-process, SITL and offboard
runs cannot disagree on a column.
"""

from __future__ import annotations

from ground.config import ETA_CHANNELS, XI_CHANNELS

TRUTH_SIZE = 33  # sim_plant.dynamics.truth_row
PLANT_ROW = 2 + TRUTH_SIZE  # t_s, ground truth, slack flag
STACK_ROW = 12  # thrust command, f_hat of psi, x, y, z, phi, theta, the reference xi_d used, L_d

# timeseries columns: the README documents each with its unit
BASE_COLUMNS = [
    "t_s",
    "q1_x_m", "q1_y_m", "q1_z_m",
    "q2_x_m", "q2_y_m", "q2_z_m",
    "q1_roll_rad", "q1_pitch_rad", "q1_yaw_rad",
    "q2_roll_rad", "q2_pitch_rad", "q2_yaw_rad",
    "q1_vx_m_s", "q1_vy_m_s", "q1_vz_m_s",
    "q2_vx_m_s", "q2_vy_m_s", "q2_vz_m_s",
    "alpha_rad", "beta_rad", "tension_n", "slack",
    "payload_x_m", "payload_y_m", "payload_z_m",
    "L_m", "L_d_m",
    "ref_x_m", "ref_y_m", "ref_z_m", "ref_yaw_rad",
    "q1_thrust_n", "q2_thrust_n",
]  # fmt: skip
UDE_CHANNELS = XI_CHANNELS + ETA_CHANNELS
UDE_UNITS = {"psi": "rad_s2", "x": "m_s2", "y": "m_s2", "z": "m_s2", "phi": "rad_s2", "theta": "rad_s2"}
FHAT_COLUMNS = [f"q{i}_fhat_{c}_{UDE_UNITS[c]}" for i in (1, 2) for c in UDE_CHANNELS]
FTRUE_COLUMNS = [f"q{i}_ftrue_{c}_m_s2" for i in (1, 2) for c in ("x", "y", "z")]
COLUMNS = BASE_COLUMNS + FHAT_COLUMNS + FTRUE_COLUMNS
