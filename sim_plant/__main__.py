"""``python -m sim_plant``: the plant process of a SITL run (also ``ycable plant``)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ycable.config import ConfigError
from ycable.procmain import process_main
from ycable.runconfig import PORTS_HELP


def build_parser(ap: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    ap = ap or argparse.ArgumentParser(prog="python -m sim_plant", description=__doc__)
    ap.add_argument("scenario", help="scenario name or TOML path")
    ap.add_argument("--out", type=Path, required=True, help="run folder for the plant's log rows and stats")
    ap.add_argument("--ports", default=None, help=PORTS_HELP)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    ap.add_argument("--speed", type=float, default=1.0, help="real-time speed factor (with --realtime)")
    ap.add_argument("--config-dir", type=Path, default=None)
    return ap


def run(args: argparse.Namespace) -> int:
    from sim_plant.server import LockstepError, PlantServer
    from ycable.runconfig import load_run_configs, parse_ports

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


def main(argv: list[str] | None = None) -> int:
    return process_main(build_parser, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
