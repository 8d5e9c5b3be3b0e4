"""The MAVLink server core, after MAVSDK's ``server_component``: a UDP endpoint with its ground-station
registry, message-interval streams, command dispatch with ACKs, REQUEST_MESSAGE and the parameter protocol.
"""
