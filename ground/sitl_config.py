"""Typed SITL settings from ``configs/sitl.toml``: HIL ports, the Zenoh link, MAVLink ids."""

from __future__ import annotations

import socket
from dataclasses import dataclass, replace
from pathlib import Path

from ground.config_file import CONFIG_DIR, ConfigError, Table, read_toml
from ground.signing_key import signing_key_path

ZENOH_MODES = ("peer", "client")
HIL_TRANSPORTS = ("tcp", "unix")  # [hil] transport: PX4's TCP (the default), or a local Unix stream socket
HIL_TRANSPORT_HELP = (
    "the lockstep's HIL link: tcp (PX4's simulator interface, the default of configs/sitl.toml) or unix (a "
    "local Unix stream socket, faster; our own flight stacks only)"
)
# The telemetry streams a flight stack's ground-station and API links offer (MAVLink message names;
# mavlink_bridge.gcs builds them). Named here so that a config's stream table is checked on load.
GCS_STREAMS = (
    "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED",
    "SYS_STATUS", "NAMED_VALUE_FLOAT",
)  # fmt: skip


@dataclass(frozen=True)
class SitlConfig:
    hil_host: str = "127.0.0.1"
    hil_ports: tuple[int, int] = (4560, 4561)
    hil_transport: str = "tcp"  # HIL_TRANSPORTS
    ground_truth_rate_hz: float = 50.0
    connect_timeout_s: float = 30.0
    lockstep_timeout_s: float = 10.0
    formation: str = "ycable"
    zenoh_mode: str = "peer"
    zenoh_host: str = "127.0.0.1"
    zenoh_ports: tuple[int, int] = (7447, 7448)
    router_endpoints: tuple[str, ...] = ()
    receive_timeout_s: float = 2.0
    peer_wait_s: float = 20.0
    system_ids: tuple[int, int] = (1, 2)
    component_id: int = 1
    plant_system_id: int = 250
    gcs_port: int = 14550
    gcs_service_hz: float = 50.0
    api_remote_ports: tuple[int, int] = (14540, 14541)
    api_local_ports: tuple[int, int] = (14580, 14581)
    gcs_streams_hz: tuple[tuple[str, float], ...] = ()
    api_streams_hz: tuple[tuple[str, float], ...] = ()
    release_hook_vehicle: int = 1  # vehicle mode: whose gripper output opens the Y cable's hook
    signing_key_file: str = ""  # MAVLink signing on every link of the run ("" = off); checked on load
    zenoh_tls_dir: str = ""  # the formation's certificates (`ycable certs`): mutual TLS + access control

    def hil_address(self, instance: int) -> tuple[socket.AddressFamily, str | tuple[str, int]]:
        """(family, address) of vehicle ``instance``'s HIL endpoint: TCP host:port, or a Unix socket in the
        abstract namespace named after the port (no file to clean up; the port keeps parallel runs apart)."""
        port = self.hil_ports[instance]
        if self.hil_transport == "unix":
            return socket.AF_UNIX, f"\0ycable-hil-{port}"
        return socket.AF_INET6 if ":" in self.hil_host else socket.AF_INET, (self.hil_host, port)

    def hil_endpoint(self, instance: int) -> str:
        """Vehicle ``instance``'s HIL endpoint for messages: tcp:host:port or unix:@ycable-hil-port."""
        family, address = self.hil_address(instance)
        if family == socket.AF_UNIX:
            return f"unix:@{str(address)[1:]}"
        return f"tcp:{self.hil_host}:{self.hil_ports[instance]}"

    def with_hil_transport(self, transport: str) -> SitlConfig:
        if transport not in HIL_TRANSPORTS:
            raise ValueError(f"HIL transport must be one of {HIL_TRANSPORTS}, not {transport!r}")
        return replace(self, hil_transport=transport)

    def with_ports(self, hil: tuple[int, int], zenoh: tuple[int, int]) -> SitlConfig:
        return replace(self, hil_ports=hil, zenoh_ports=zenoh)

    def all_ports(self) -> list[int]:
        """Every port of a run, in the order ``with_all_ports`` takes them."""
        return [*self.hil_ports, *self.zenoh_ports, self.gcs_port, *self.api_remote_ports, *self.api_local_ports]

    def with_all_ports(self, ports: list[int]) -> SitlConfig:
        p = list(ports)
        return replace(
            self, hil_ports=(p[0], p[1]), zenoh_ports=(p[2], p[3]), gcs_port=p[4],
            api_remote_ports=(p[5], p[6]), api_local_ports=(p[7], p[8]),
        )  # fmt: skip


def _port(t: Table, name: str) -> int:
    v = t.number(name, ge=1, le=65534)
    if v != int(v):
        raise t.error(name, f"must be an integer port, got {v:g}")
    return int(v)


def _ident(t: Table, name: str, value: float) -> int:
    if value != int(value) or not 1 <= value <= 255:
        raise t.error(name, f"MAVLink ids are integers in 1..255, got {value:g}")
    return int(value)


def _tls_dir(t: Table) -> str:
    """[zenoh] tls_dir, relative to the config's folder; '' (plain TCP) when empty. The files each vehicle
    needs are checked when its link opens (zenoh_link.security), where the error names them."""
    folder = t.path("tls_dir")
    if folder is None:
        return ""
    if not (folder / "ca.pem").is_file():
        raise t.error("tls_dir", f"{folder} holds no ca.pem (make the certificates with `ycable certs {folder}`)")
    return str(folder)


def load_sitl(path: str | Path | None = None) -> SitlConfig:
    path = Path(path) if path else CONFIG_DIR / "sitl.toml"
    root = Table(read_toml(path), path)
    hil = root.table("hil")
    zen = root.table("zenoh")
    mav = root.table("mavlink")
    vm = root.table("vehicle_mode")
    sign = root.table("signing", required=False)
    key_file = signing_key_path(sign, "key_file")
    hook = vm.number("release_hook_vehicle")
    if hook not in (1, 2):
        raise vm.error("release_hook_vehicle", f"must be 1 or 2 (whose gripper opens the hook), got {hook:g}")
    hil_base = _port(hil, "base_port")
    zen_base = _port(zen, "base_port")
    routers = zen.raw("router_endpoints", [])
    if not isinstance(routers, list) or not all(isinstance(r, str) for r in routers):
        raise zen.error("router_endpoints", "must be a list of endpoint strings like 'tcp/host:7447'")
    ids = mav.vector("system_ids", 2)
    streams = {}
    for table in ("gcs_streams", "api_streams"):
        t = root.table(table, required=False)
        streams[table] = tuple((name, t.number(name, ge=0, le=1000)) for name in sorted(t.data))
        t.done()
    cfg = SitlConfig(
        hil_host=hil.string("host"),
        hil_transport=hil.string("transport", "tcp", choices=HIL_TRANSPORTS),
        hil_ports=(hil_base, hil_base + 1),
        ground_truth_rate_hz=hil.number("ground_truth_rate_hz", gt=0),
        connect_timeout_s=hil.number("connect_timeout_s", gt=0),
        lockstep_timeout_s=hil.number("lockstep_timeout_s", gt=0),
        formation=zen.string("formation"),
        zenoh_mode=zen.string("mode", choices=ZENOH_MODES),
        zenoh_host=zen.string("host"),
        zenoh_ports=(zen_base, zen_base + 1),
        router_endpoints=tuple(routers),
        zenoh_tls_dir=_tls_dir(zen),
        receive_timeout_s=zen.number("receive_timeout_s", gt=0),
        peer_wait_s=zen.number("peer_wait_s", gt=0),
        system_ids=(_ident(mav, "system_ids", ids[0]), _ident(mav, "system_ids", ids[1])),
        component_id=_ident(mav, "component_id", mav.number("component_id")),
        plant_system_id=_ident(mav, "plant_system_id", mav.number("plant_system_id")),
        gcs_port=_port(mav, "gcs_port"),
        gcs_service_hz=mav.number("gcs_service_hz", gt=0, le=1000),
        api_remote_ports=(_port(mav, "api_remote_base_port"), _port(mav, "api_remote_base_port") + 1),
        api_local_ports=(_port(mav, "api_local_base_port"), _port(mav, "api_local_base_port") + 1),
        gcs_streams_hz=streams["gcs_streams"],
        api_streams_hz=streams["api_streams"],
        release_hook_vehicle=int(hook),
        signing_key_file=key_file,
    )
    for t in (root, hil, zen, mav, vm, sign):
        t.done()
    for table, rates in (("gcs_streams", cfg.gcs_streams_hz), ("api_streams", cfg.api_streams_hz)):
        for name, _ in rates:
            if name not in GCS_STREAMS:
                raise ConfigError(path, f"{table}.{name}", f"unknown stream; streams: {', '.join(GCS_STREAMS)}")
    if cfg.system_ids[0] == cfg.system_ids[1]:
        raise ConfigError(path, "mavlink.system_ids", "the two vehicles need different system ids")
    if cfg.zenoh_mode == "client" and not cfg.router_endpoints:
        raise ConfigError(path, "zenoh.router_endpoints", "client mode needs at least one router endpoint")
    return cfg
