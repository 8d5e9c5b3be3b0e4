"""The plant: the Y-cable physics of both vehicles and the payload, served to flight stacks over PX4's
simulator interface (lockstep) or behind simulated PX4/ArduPilot vehicles on their MAVLink ports.
"""
