"""``ycable flightstack SCENARIO --instance N``: one vehicle's flight-stack process of a SITL run."""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path

from ground.config_file import ConfigError
from ground.runconfig import DISTURB_HELP, PORTS_HELP, disturb_overrides, load_run_configs, parse_ports
from ground.sitl_config import HIL_TRANSPORT_HELP, HIL_TRANSPORTS
from ycable.harness.flightstack_process import FlightStackProcess
from ycable.process import install_stop_handlers


def build_parser(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add this process's arguments to ``ap`` (the ``ycable`` subcommand's parser)."""
    ap.add_argument("scenario", help="scenario name or TOML path (vehicle 1 flies its reference as a mission)")
    ap.add_argument("--instance", type=int, choices=(0, 1), required=True, help="0: vehicle 1, 1: vehicle 2")
    ap.add_argument("--out", type=Path, required=True, help="run folder (log rows, stats, .tlog)")
    ap.add_argument("--ports", default=None, help=PORTS_HELP)
    ap.add_argument("--hil-transport", choices=HIL_TRANSPORTS, default=None, help=HIL_TRANSPORT_HELP)
    ap.add_argument("--realtime", action="store_true", help="real-time run: vehicle 1 takes offboard setpoints")
    ap.add_argument("--params", type=Path, default=None, help="a QGroundControl .params file to load at start")
    ap.add_argument("--epsilon", type=float, default=None)
    ap.add_argument("--no-ude", action="store_true")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--config-dir", type=Path, default=None)
    ap.add_argument("--disturb", action="append", metavar="KEY=VALUE", help=DISTURB_HELP)
    return ap


def run(args: argparse.Namespace) -> int:

    install_stop_handlers()  # SIGTERM unwinds like Ctrl-C: sockets, Zenoh and the records close cleanly

    fmt = f"%(asctime)s.%(msecs)03d vehicle{args.instance + 1} %(levelname)s %(message)s"
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, datefmt="%H:%M:%S", format=fmt)
    try:
        cfgs = load_run_configs(
            args.scenario, args.config_dir, args.duration, args.epsilon, disturb_overrides(args.disturb)
        )
        if args.ports:
            cfgs = replace(cfgs, sitl=cfgs.sitl.with_all_ports(parse_ports(args.ports, len(cfgs.sitl.all_ports()))))
        if args.hil_transport is not None:
            cfgs = replace(cfgs, sitl=cfgs.sitl.with_hil_transport(args.hil_transport))
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        proc = FlightStackProcess(args.instance, cfgs, args.out, not args.no_ude, args.realtime, args.params)
    except (ConfigError, ValueError) as exc:  # e.g. a bad line in --params: nothing was applied
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        proc.connect()
        proc.run()
    except ConnectionError as exc:
        logging.getLogger("flightstack").error("%s", exc)
        return 3
    except KeyboardInterrupt:
        return 130
    finally:
        proc.close()
    return 0
