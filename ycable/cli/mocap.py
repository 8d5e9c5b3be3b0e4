"""``ycable mocap-relay``: PX4 SIH ground truth -> each PX4 as external vision, in one lab frame.

Run it beside PX4 SIH instances 0..N-1 (each booted with configs/mocap.toml's [px4] parameters)::

    ycable mocap-relay --instances 2
    ycable mocap-relay --print-params      # the [px4] set as PX4_PARAM_ exports for `px4 -i N`

Settings: configs/mocap.toml; docs/px4.md "Motion-capture setup".
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from ground.mocap_config import LabOrigin, MocapConfig, load_mocap
from ycable.cli.common import EXIT_OK, UsageError, user_input
from ycable.process import install_stop_handlers
from ycable.tools.argtypes import positive_float


def _origin(text: str) -> LabOrigin:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT in deg, deg, m, got {text!r}") from None
    if not (-90 < lat < 90 and -180 <= lon <= 180 and abs(alt) < 1e5):
        raise argparse.ArgumentTypeError(f"latitude, longitude or altitude out of range: {text!r}")
    return LabOrigin(lat, lon, alt)


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value >= 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def px4_value(value: float) -> str:
    """A parameter value as PX4's ``param set`` reads it: integers without a decimal point or exponent."""
    return str(int(value)) if value == int(value) else repr(value)


def build_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--instances", type=int, default=2, metavar="N", help="PX4 instances 0..N-1 (default 2)")
    p.add_argument("--first-instance", type=int, default=0, metavar="K", help="relay instances K..K+N-1 (default 0)")
    p.add_argument("--config", metavar="FILE", help="mocap settings (default configs/mocap.toml)")
    p.add_argument("--origin", type=_origin, metavar="LAT,LON,ALT", help="lab origin, overrides [lab_origin]")
    p.add_argument("--rate", type=positive_float, metavar="HZ", help="truth rate asked of PX4 ([relay] truth_rate_hz)")
    p.add_argument("--noise", type=_non_negative, metavar="M", help="position noise sigma [m] (imperfections)")
    p.add_argument("--latency", type=_non_negative, metavar="S", help="added latency [s] (imperfections)")
    p.add_argument("--mocap-rate", type=_non_negative, metavar="HZ", help="at most this send rate (0: every sample)")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the noise (imperfections)")
    p.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--record", metavar="FILE.csv", help="write every sent sample with its truth to this CSV")
    p.add_argument("--print-params", action="store_true", help="print the [px4] parameters as PX4_PARAM_ exports")


def configure(args: argparse.Namespace) -> MocapConfig:
    """The config file with the command line's overrides, validated (UsageError on bad input)."""
    with user_input():
        cfg = load_mocap(args.config)
    imp = cfg.imperfections
    imp = replace(
        imp,
        position_sigma_m=imp.position_sigma_m if args.noise is None else args.noise,
        latency_s=imp.latency_s if args.latency is None else args.latency,
        rate_hz=imp.rate_hz if args.mocap_rate is None else args.mocap_rate,
        seed=imp.seed if args.seed is None else args.seed,
    )
    if imp.latency_s >= cfg.stale_timeout_s:
        raise UsageError(
            f"--latency {imp.latency_s:g} s must be below [relay] stale_timeout_s {cfg.stale_timeout_s:g} s"
        )
    if not (1 <= args.instances and 0 <= args.first_instance and args.first_instance + args.instances <= 10):
        raise UsageError(f"instances {args.first_instance}..{args.first_instance + args.instances - 1}: PX4 SITL's "
                         "per-instance ports hold for instances 0..9")  # fmt: skip
    return replace(
        cfg,
        origin=args.origin or cfg.origin,
        truth_rate_hz=args.rate or cfg.truth_rate_hz,
        imperfections=imp,
    )


def run(args: argparse.Namespace) -> int:
    from ycable.mocap.relay import run_relay

    cfg = configure(args)
    if args.print_params:
        for name, value in cfg.px4_params:
            print(f"export PX4_PARAM_{name}={px4_value(value)}")
        return EXIT_OK
    install_stop_handlers()
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, datefmt="%H:%M:%S",
                        format="%(asctime)s mocap-relay %(levelname)s %(message)s")  # fmt: skip
    try:  # the relay logs its summary however it ends
        run_relay(cfg, list(range(args.first_instance, args.first_instance + args.instances)), duration_s=args.duration,
                  record_path=Path(args.record) if args.record else None)  # fmt: skip
    except (KeyboardInterrupt, SystemExit):  # Ctrl-C / SIGTERM: the normal way to stop it
        pass
    return EXIT_OK


def register_mocap_relay(sub: Any) -> None:
    p = sub.add_parser("mocap-relay", help="PX4 SIH ground truth -> each PX4 as external vision (one lab frame)")
    build_parser(p)
    p.set_defaults(func=run)
