"""The bottom layer: what every other package needs and nothing of theirs.

Typed configs and their TOML reading (``config_file``, ``config``, ``scenario``, ``sitl_config``,
``offboard_config``, ``runconfig``), kinematics and the airframe geometry, the reference spec, the
peer packet the vehicles share and the layout of every log row. Imports nothing from the project.
"""
