"""``ycable offboard``: fly the cooperative position loop on a PX4 or ArduPilot vehicle over MAVLink.

One process per vehicle (``--instance 0 --vehicle udpin:0.0.0.0:14540``), the two exchanging their
packets over Zenoh (configs/sitl.toml [zenoh]), or one process for both (``--instance 0 --vehicle A
--instance 1 --vehicle B``). Settings: configs/offboard.toml; gains: configs/gains.toml; vehicle 1
flies ``--scenario``'s reference, anchored where it is when it takes control.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

from ground.config_file import ConfigError
from ground.offboard_config import load_offboard
from ground.offboard_gains import MODEL_NAMES
from ground.runconfig import PORTS_HELP, load_run_configs, parse_ports
from ycable.offboard.controller import OffboardError, VehicleController, VehicleOptions
from ycable.offboard.runner import run_controllers
from ycable.process import install_stop_handlers

EXIT_CONFIG = 2
EXIT_NO_VEHICLE = 3


def build_parser(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add this process's arguments to ``ap`` (the ``ycable`` subcommand's parser)."""
    ap.add_argument(
        "--instance",
        type=int,
        choices=(0, 1),
        action="append",
        required=True,
        help="0: vehicle 1 (flies the mission), 1: vehicle 2; give it twice for both in one process",
    )
    ap.add_argument(
        "--vehicle",
        action="append",
        required=True,
        metavar="CONNECTION",
        help="pymavlink connection of the autopilot, per --instance: udpin:0.0.0.0:14540, "
        "/dev/ttyACM0,921600, tcp:host:5760",
    )
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument(
        "--autopilot-model",
        choices=MODEL_NAMES,
        default=None,
        help="offboard_gains.toml [model.NAME] the lag-aware UDE compares with (default: the --autopilot's; "
        "px4_plant: PX4 flying our airframe inside the plant, as `ycable sitl --px4` starts it)",
    )
    ap.add_argument(
        "--sysid",
        type=int,
        action="append",
        default=None,
        metavar="N",
        help="the autopilot's MAVLink system id, per --instance (default: configs/sitl.toml "
        "[mavlink] system_ids); HEARTBEATs of other systems on the link are ignored",
    )
    ap.add_argument(
        "--arm",
        action="store_true",
        help="arm the vehicle (only once both vehicles report healthy telemetry); "
        "without it, arming comes from the pilot or a ground station's ARM to this controller",
    )
    ap.add_argument(
        "--takeoff",
        action="store_true",
        help="arm (implies --arm) and take off with the autopilot's own take-off (PX4 AUTO.TAKEOFF; ArduCopter "
        "NAV_TAKEOFF in GUIDED) to offboard.toml [mode] takeoff_height_m, then engage; without it the vehicle "
        "must be airborne",
    )
    ap.add_argument(
        "--gcs",
        action="append",
        default=None,
        metavar="udpout:HOST:PORT",
        help="this controller's own ground-station link, per --instance (telemetry, parameters, "
        "STATUSTEXT, ARM requests); once a ground station was heard, its loss hands back to hold",
    )
    ap.add_argument("--scenario", default="scenario1", help="vehicle 1's reference (a scenario name or TOML path)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the .tlog, log rows and stats")
    ap.add_argument("--ports", default=None, help=PORTS_HELP + "; only the ZENOH ports are used here")
    ap.add_argument("--config-dir", type=Path, default=None)
    ap.add_argument("--offboard-config", type=Path, default=None, help="default: CONFIG_DIR/offboard.toml")
    ap.add_argument("--epsilon", type=float, default=None)
    ap.add_argument("--duration", type=float, default=None, help="mission duration (default: the scenario's)")
    ap.add_argument(
        "--speed", type=float, default=1.0, help="clock speed factor: match the simulated vehicle's --speed (SITL only)"
    )
    ap.add_argument(
        "--exit-at-end",
        action="store_true",
        help="vehicle 1: hand back to hold and exit when the scenario's duration has been flown",
    )
    return ap


def run(args: argparse.Namespace) -> int:

    install_stop_handlers()  # also when started as `ycable offboard`: Ctrl-C and SIGTERM both hand back
    name = "+".join(f"offboard{i + 1}" for i in args.instance)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, datefmt="%H:%M:%S",
                        format=f"%(asctime)s.%(msecs)03d {name} %(levelname)s %(message)s")  # fmt: skip
    log = logging.getLogger("offboard")
    try:
        if len(set(args.instance)) != len(args.instance) or len(args.vehicle) != len(args.instance):
            raise ValueError("give one --vehicle per --instance, each instance once")
        if args.gcs is not None and len(args.gcs) != len(args.instance):
            raise ValueError("give one --gcs per --instance (or none)")
        if args.sysid is not None and (
            len(args.sysid) != len(args.instance) or not all(1 <= v <= 255 for v in args.sysid)
        ):
            raise ValueError("give one --sysid (1..255) per --instance (or none)")
        if not args.speed > 0:
            raise ValueError("--speed must be > 0")
        cfgs = load_run_configs(args.scenario, args.config_dir, args.duration, args.epsilon)
        if args.ports:
            cfgs = replace(cfgs, sitl=cfgs.sitl.with_all_ports(parse_ports(args.ports, len(cfgs.sitl.all_ports()))))
        ocfg_path = args.offboard_config or ((args.config_dir / "offboard.toml") if args.config_dir else None)
        ocfg = load_offboard(ocfg_path)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    out = args.out or Path("runs") / time.strftime("offboard-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    controllers: list[VehicleController] = []
    try:
        for k, inst in enumerate(args.instance):
            opts = VehicleOptions(inst, args.vehicle[k], args.autopilot, args.arm or args.takeoff,
                                  args.gcs[k] if args.gcs else None, args.exit_at_end and inst == 0,
                                  args.sysid[k] if args.sysid else None, takeoff=args.takeoff,
                                  autopilot_model=args.autopilot_model)  # fmt: skip
            controllers.append(VehicleController(opts, cfgs, ocfg, out))
            log.info("vehicle %d: %s on %s, records in %s", inst + 1, args.autopilot, args.vehicle[k], out)
        return run_controllers(controllers, ocfg, args.speed)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except OffboardError as exc:
        log.error("%s", exc)
        return EXIT_NO_VEHICLE
    finally:
        for c in controllers:
            try:
                stats = c.finish()
                log.info("vehicle %d: %s (%s), %d setpoints sent", c.vehicle_id, stats["phase"],
                         stats["handed_back_because"] or "-", stats["setpoints"])  # fmt: skip
            except Exception:
                log.exception("vehicle %d: cannot write its records", c.vehicle_id)
