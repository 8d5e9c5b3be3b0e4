"""``ycable plant SCENARIO``: the plant process of a SITL run (``--vehicle-mode``: behind simulated autopilots)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ground.ardupilot_sim_config import load_ardupilot_sim
from ground.config_file import ConfigError
from ground.disturbances import check_applicable
from ground.mocap_config import load_mocap
from ground.offboard_config import load_offboard
from ground.px4_sim_config import load_px4_sim
from ground.runconfig import DISTURB_HELP, PORTS_HELP, RunConfigs, disturb_overrides, load_run_configs, parse_ports
from ground.sim_estimate_config import load_sim_estimate
from ground.sitl_config import HIL_TRANSPORT_HELP, HIL_TRANSPORTS, SitlConfig
from sim_plant.arducopter_vehicle import GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST
from sim_plant.ardupilot_server import ArduPilotJsonServer, JsonLockstepError
from sim_plant.px4_server import Px4PlantServer
from sim_plant.server import LockstepError, PlantServer
from sim_plant.vehicle_mode import ArduPilotParams, VehicleModeServer
from ycable.process import install_stop_handlers


def build_parser(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add this process's arguments to ``ap`` (the ``ycable`` subcommand's parser)."""
    ap.add_argument("scenario", help="scenario name or TOML path")
    ap.add_argument("--out", type=Path, required=True, help="run folder for the plant's log rows and stats")
    ap.add_argument("--ports", default=None, help=PORTS_HELP)
    ap.add_argument("--hil-transport", choices=HIL_TRANSPORTS, default=None, help=HIL_TRANSPORT_HELP)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--disturb", action="append", metavar="KEY=VALUE", help=DISTURB_HELP)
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
        "--ardupilot-sim",
        type=int,
        nargs=2,
        default=None,
        metavar=("N1", "N2"),
        help="be the JSON physics of ArduCopter SITL instances N1 and N2 (`arducopter --model JSON -I N`: UDP "
        "9002+10N, configs/ardupilot_sim.toml); runs until stopped or --duration",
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
        cfg = load_run_configs(
            args.scenario, args.config_dir, duration_s=args.duration, disturb=disturb_overrides(args.disturb)
        )
        sitl = cfg.sitl
        if args.ports:
            sitl = sitl.with_all_ports(parse_ports(args.ports, len(sitl.all_ports())))
        if args.hil_transport is not None:
            sitl = sitl.with_hil_transport(args.hil_transport)
        if not args.speed > 0:
            raise ValueError("--speed must be > 0")
        behind_autopilots = args.vehicle_mode or args.px4_sim or args.ardupilot_sim is not None
        check_applicable(cfg.scenario.disturbances, "autopilot" if behind_autopilots else "sitl", cfg.scenario.source)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    if args.vehicle_mode:
        return _run_vehicle_mode(args, cfg, sitl)
    if args.px4_sim:
        return _run_px4_sim(args, cfg, sitl)
    if args.ardupilot_sim is not None:
        return _run_ardupilot_sim(args, cfg, sitl)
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


def _config(args: argparse.Namespace, name: str) -> Path | None:
    return (args.config_dir / name) if args.config_dir else None


def _serve_until_stopped(make: Callable[[], Any], lockstep_errors: tuple[type[Exception], ...]) -> int:
    """Build a server (a config or socket error: exit 2), run it until Ctrl-C / SIGTERM (how these runs end;
    the rows and stats are written either way: exit 0), a lockstep timeout (3) or a plant fault (4)."""
    try:
        server = make()
    except (ConfigError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        stats = server.run()
    except lockstep_errors as exc:
        logging.getLogger("sim_plant").error("%s", exc)
        return 3
    except KeyboardInterrupt:
        return 0
    finally:
        server.close()
    return 4 if stats["plant_fault"] else 0


def _run_px4_sim(args: argparse.Namespace, cfg: RunConfigs, sitl: SitlConfig) -> int:
    def make() -> Px4PlantServer:
        px4 = load_px4_sim(_config(args, "px4_sim.toml"))
        mocap = load_mocap(_config(args, "mocap.toml")) if args.px4_frame == "mocap" else None
        return Px4PlantServer(cfg.scenario, cfg.vehicle, cfg.gains, sitl, args.out, px4, args.duration, args.speed,
                              mocap)  # fmt: skip

    return _serve_until_stopped(make, (LockstepError,))


def _run_ardupilot_sim(args: argparse.Namespace, cfg: RunConfigs, sitl: SitlConfig) -> int:
    def make() -> ArduPilotJsonServer:
        ap_cfg = load_ardupilot_sim(_config(args, "ardupilot_sim.toml"))
        return ArduPilotJsonServer(cfg.scenario, cfg.vehicle, ap_cfg, tuple(args.ardupilot_sim), args.out,
                                   sitl.hil_host, sitl.release_hook_vehicle, args.speed, args.duration)  # fmt: skip

    return _serve_until_stopped(make, (JsonLockstepError,))


def _run_vehicle_mode(args: argparse.Namespace, cfg: RunConfigs, sitl: SitlConfig) -> int:
    def make() -> VehicleModeServer:
        ardupilot = None
        if args.autopilot == "ardupilot":  # the vehicles' parameters, as the offboard controllers expect them
            o = load_offboard(_config(args, "offboard.toml"))
            guid = GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST if o.ardupilot_thrust_meaning == "thrust" else 0
            ardupilot = ArduPilotParams(guid, o.climb_rate_up_m_s, o.climb_rate_down_m_s)
        estimate = load_sim_estimate(_config(args, "sim_estimate.toml"))
        if args.exact_estimate:
            estimate = estimate.exact()
        return VehicleModeServer(cfg.scenario, cfg.vehicle, cfg.gains, sitl, args.out, speed=args.speed,
                                 com_of_loss_t_s=args.com_of_loss_t, max_duration_s=args.duration,
                                 ardupilot=ardupilot, estimate=estimate)  # fmt: skip

    return _serve_until_stopped(make, ())
