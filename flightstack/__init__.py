"""The control law and its pure helpers (PX4's ``PositionControl`` side): guidance (29)-(38), the UDE
robust cooperative controller (39)-(59), the attitude loop, the commander, the offboard supervisor and
telemetry checks. No sockets, no processes; every harness runs these same classes.
"""
