"""MAVLink: the one server core (``server/``) that the flight stacks' ground-station links, the offboard
controllers' link and the simulated autopilots share, the HIL codec of PX4's simulator interface, the
PX4/ArduPilot dialect and mode numbers, the parameter table and .tlog writing.
"""
