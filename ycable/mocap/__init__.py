"""Motion capture for PX4 SITL: SIH ground truth relayed to each PX4 as external vision in one lab frame.

``lab_frame`` (truth -> lab NED sample), ``odometry`` (the ODOMETRY PX4's EKF2 fuses) and
``imperfections`` (seeded noise, latency, rate) are pure; ``relay`` owns the sockets. The CLI is
``ycable mocap-relay`` (ycable/cli/mocap.py); the settings are configs/mocap.toml.
"""
