"""The subcommands that are processes of a run: ``ycable plant``, ``ycable flightstack``, ``ycable offboard``,
``ycable px4-position``."""

from __future__ import annotations

from typing import Any

# each register function imports its own process's module: a child process loads only its own


def register_plant(sub: Any) -> None:
    import ycable.harness.plant_main as plant_main

    p = sub.add_parser("plant", help="the SITL plant process (started by ycable sitl)")
    plant_main.build_parser(p)
    p.set_defaults(func=plant_main.run)


def register_flightstack(sub: Any) -> None:
    import ycable.harness.flightstack_main as fs_main

    p = sub.add_parser("flightstack", help="one SITL flight-stack process (started by ycable sitl)")
    fs_main.build_parser(p)
    p.set_defaults(func=fs_main.run)


def register_px4_position(sub: Any) -> None:
    import ycable.offboard.position_baseline as position_baseline

    help_ = (
        "the baseline: two PX4 (or ArduCopter) vehicles fly their references with the autopilot's own "
        "position control (position setpoints), no cooperative controller"
    )
    p = sub.add_parser("px4-position", help=help_)
    position_baseline.build_parser(p)
    p.set_defaults(func=position_baseline.run)


def register_offboard(sub: Any) -> None:
    import ycable.offboard.main as ob_main

    p = sub.add_parser("offboard", help="fly the cooperative position loop on PX4/ArduPilot vehicles over MAVLink")
    ob_main.build_parser(p)
    p.set_defaults(func=ob_main.run)
