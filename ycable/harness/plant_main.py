"""``ycable plant SCENARIO``: the plant process of a SITL run (``--vehicle-mode``: behind simulated autopilots)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ground.config_file import ConfigError
from ground.mocap_config import load_mocap
from ground.offboard_config import load_offboard
from ground.px4_sim_config import load_px4_sim
from ground.runconfig import PORTS_HELP, RunConfigs, load_run_configs, parse_ports
from ground.sim_estimate_config import load_sim_estimate
from ground.sitl_config import SitlConfig
from sim_plant.arducopter_vehicle import GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST
from sim_plant.px4_server import Px4PlantServer
from sim_plant.server import LockstepError, PlantServer
from sim_plant.vehicle_mode import ArduPilotParams, VehicleModeServer
from ycable.process import install_stop_handlers


def build_parser(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add this process's arguments to ``ap`` (the ``ycable`` subcommand's parser)."""
    ap.add_argument("scenario", help="scenario name or TOML path")
    ap.add_argument("--out", type=Path, required=True, help="run folder for the plant's log rows and stats")
    ap.add_argument("--ports", default=None, help=PORTS_HELP)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    ap.add_argument("--speed", type=float, default=1.0, help="real-time speed factor (with --realtime)")
    ap.add_argument("--config-dir", type=Path, default=None)
    ap.add_argument(
        "--vehicle-mode",
        action="store_true",
        help="each quadrotor is a PX4-like vehicle on its MAVLink offboard port (udp 14580+N -> 14540+N); "
        "runs paced to the wall clock (times --speed) until stopped or --duration",
    )
    ap.add_argument(
        "--px4-sim",
        action="store_true",
        help="be PX4 SITL's simulator: two PX4 instances (PX4_SIM_MODEL=none_iris) connect on the HIL ports "
        "(tcp 4560+N) and fly the plant in lockstep (configs/px4_sim.toml); runs until stopped or --duration",
    )
    ap.add_argument(
        "--px4-frame",
        choices=("mocap", "gps"),
        default="mocap",
        help="with --px4-sim: also be the lab's motion capture (external-vision ODOMETRY in the plant frame, "
        "configs/mocap.toml), or GPS only",
    )
    ap.add_argument(
        "--exact-estimate",
        action="store_true",
        help="vehicle mode: the vehicles report their true state in their frames (no EKF error from "
        "sim_estimate.toml [mocap]), for checks of the telemetry path against known positions",
    )
    ap.add_argument(
        "--com-of-loss-t",
        type=float,
        default=1.0,
        help="vehicle mode: PX4 COM_OF_LOSS_T, offboard loss -> Hold after this many seconds",
    )
    ap.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        default="px4",
        help="vehicle mode: the simulated vehicles' dialect; ardupilot takes GUID_OPTIONS and WPNAV_SPEED_UP/DN "
        "from offboard.toml [ardupilot] (thrust_meaning, climb rates)",
    )
    return ap


def run(args: argparse.Namespace) -> int:

    install_stop_handlers()  # SIGTERM unwinds like Ctrl-C: sockets, Zenoh and the records close cleanly

    logging.basicConfig(level=logging.INFO, format="%(asctime)s.%(msecs)03d plant %(levelname)s %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)  # fmt: skip
    try:
        cfg = load_run_configs(args.scenario, args.config_dir, duration_s=args.duration)
        sitl = cfg.sitl
        if args.ports:
            sitl = sitl.with_all_ports(parse_ports(args.ports, len(sitl.all_ports())))
        if not args.speed > 0:
            raise ValueError("--speed must be > 0")
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    if args.vehicle_mode:
        return _run_vehicle_mode(args, cfg, sitl)
    if args.px4_sim:
        return _run_px4_sim(args, cfg, sitl)
    server = PlantServer(cfg.scenario, cfg.vehicle, cfg.gains, sitl, args.out, args.realtime, args.speed)
    try:
        stats = server.run()
    except LockstepError as exc:
        logging.getLogger("sim_plant").error("%s", exc)
        return 3
    except KeyboardInterrupt:
        return 130
    finally:
        server.close()
    return 4 if stats["plant_fault"] else 0


def _run_px4_sim(args: argparse.Namespace, cfg: RunConfigs, sitl: SitlConfig) -> int:
    try:
        px4 = load_px4_sim((args.config_dir / "px4_sim.toml") if args.config_dir else None)
        mocap = None
        if args.px4_frame == "mocap":
            mocap = load_mocap((args.config_dir / "mocap.toml") if args.config_dir else None)
        server = Px4PlantServer(cfg.scenario, cfg.vehicle, cfg.gains, sitl, args.out, px4, args.duration, args.speed,
                                mocap)  # fmt: skip
    except (ConfigError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        stats = server.run()
    except LockstepError as exc:
        logging.getLogger("sim_plant").error("%s", exc)
        return 3
    except KeyboardInterrupt:
        return 0  # Ctrl-C / SIGTERM is how a PX4 run ends; rows and stats are written
    finally:
        server.close()
    return 4 if stats["plant_fault"] else 0


def _run_vehicle_mode(args: argparse.Namespace, cfg: RunConfigs, sitl: SitlConfig) -> int:

    try:
        ardupilot = None
        if args.autopilot == "ardupilot":  # the vehicles' parameters, as the offboard controllers expect them
            o = load_offboard((args.config_dir / "offboard.toml") if args.config_dir else None)
            guid = GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST if o.ardupilot_thrust_meaning == "thrust" else 0
            ardupilot = ArduPilotParams(guid, o.climb_rate_up_m_s, o.climb_rate_down_m_s)
        estimate = load_sim_estimate((args.config_dir / "sim_estimate.toml") if args.config_dir else None)
        if args.exact_estimate:
            estimate = estimate.exact()
        server = VehicleModeServer(cfg.scenario, cfg.vehicle, cfg.gains, sitl, args.out, speed=args.speed,
                                   com_of_loss_t_s=args.com_of_loss_t, max_duration_s=args.duration,
                                   ardupilot=ardupilot, estimate=estimate)  # fmt: skip
    except (ConfigError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        stats = server.run()
    except KeyboardInterrupt:
        return 0  # Ctrl-C is how a vehicle-mode run ends; rows and stats are written
    finally:
        server.close()
    return 4 if stats["plant_fault"] else 0
