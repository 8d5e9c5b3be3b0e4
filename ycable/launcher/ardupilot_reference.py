"""Real ArduCopter SITL on its own physics as a reference vehicle: N instances, homes apart, one shared frame.

What a user flying ``ycable offboard --autopilot ardupilot`` against ArduCopter SITL starts by hand, done by
the tests and benches the same way each time. Instance K + i (``arducopter --model + -I K+i``) runs in
``ardupilot_<i+1>/`` of the run folder with ArduPilot's SITL copter defaults, ``ID.parm`` (``MAV_SYSID``: this
firmware's name; releases before 4.7 call it ``SYSID_THISMAV``) and ``--home`` its own home; MAVLink on
SERIAL0, TCP 5760 + 10 (K + i). It is stopped by its own process group, never by name.

The shared frame (``frame = "mocap"``): SITL's simulated motion capture (``--serial5=sim:vicon:``,
libraries/SITL/SIM_Vicon.cpp) feeds each EKF3 as external navigation (``EK3_SRC1_*`` = 6, no GPS). SIM_Vicon
reports the vehicle's true position about its *own* home; a lab's motion capture has one frame for all
vehicles, so each instance's feed is shifted by its home's offset from vehicle 1's home (``SIM_VICON_GLIT_*``,
an earth-frame offset SIM_Vicon adds to every sample) and every EKF's origin is set to vehicle 1's home
(SET_GPS_GLOBAL_ORIGIN). Both local frames are then vehicle 1's home frame: ``[frame] source = "mocap"``.
``frame = "gps"`` keeps ArduPilot's simulated GPS instead (each EKF its own origin).
"""

from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ground.geodesy import geodetic_from_ned, ned_from_geodetic
from ycable.launcher import ardupilot_process as apx
from ycable.launcher.children import port_free

VICON_ARGS = ("--serial5=sim:vicon:",)
VICON_NOISE_M = 0.001  # SIM_VICON_P_SD: a motion-capture system's position noise (1-sigma)
READY_TIMEOUT_S = 90.0  # boot, EKF3 alignment on external navigation, the pre-arm checks (wall clock)


@dataclass
class ReferenceCopter:
    """One running instance."""

    index: int  # 0: vehicle 1
    instance: int
    sysid: int
    home: tuple[float, float, float]  # lat deg, lon deg, alt m AMSL
    folder: Path
    proc: subprocess.Popen[bytes]

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{apx.SERIAL0_BASE + 10 * self.instance}"


def homes_apart(first: tuple[float, float, float], offsets_ne_m: list[tuple[float, float]]) -> list[tuple[float, ...]]:
    """Homes at the given north/east offsets [m] from ``first`` (same altitude)."""
    return [geodetic_from_ned(n, e, 0.0, *first) for n, e in offsets_ne_m]


def frame_params(frame: str, home: tuple[float, float, float], home1: tuple[float, float, float]) -> dict[str, float]:
    """ArduCopter parameters of the shared frame (module docstring) for a vehicle at ``home``."""
    if frame == "gps":
        return {}
    if frame != "mocap":
        raise ValueError(f"frame must be 'mocap' or 'gps', got {frame!r}")
    n, e, d = ned_from_geodetic(*home, *home1)
    return {
        "GPS1_TYPE": 0, "VISO_TYPE": 1, "SERIAL5_PROTOCOL": 2,
        "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 6, "EK3_SRC1_POSZ": 6, "EK3_SRC1_VELZ": 6,
        "SIM_VICON_GLIT_X": float(n), "SIM_VICON_GLIT_Y": float(e), "SIM_VICON_GLIT_Z": float(d),
        "SIM_VICON_P_SD": VICON_NOISE_M,
        # SITL's motion capture (SERIAL5, the fourth MAVLink channel: MAV4) cannot sign: with a signing key
        # stored, ArduPilot would drop its VISION_POSITION_ESTIMATEs ("VisOdom: not healthy") unless
        # signing is off on that channel (MAVn_OPTIONS bit 0); without a key the option changes nothing
        "MAV4_OPTIONS": 1,
    }  # fmt: skip


def start_reference_copters(
    root: Path,
    out_dir: Path,
    homes: list[tuple[float, ...]],
    first_instance: int,
    sysids: list[int],
    frame: str = "mocap",
    params: dict[str, float] | None = None,
) -> list[ReferenceCopter]:
    """Start one instance per home, wait until each is ready to arm (its EKF origin set first in a mocap
    frame); on any failure every instance started is stopped again. ``params``: more parameters for all."""
    binary = apx.arducopter_binary(root)
    home1 = tuple(homes[0])
    copters: list[ReferenceCopter] = []
    try:
        for i, home in enumerate(homes):
            h = (float(home[0]), float(home[1]), float(home[2]))
            folder = out_dir / f"ardupilot_{i + 1}"
            folder.mkdir(parents=True, exist_ok=True)
            own = apx.write_parm(out_dir / f"reference_{i + 1}.parm", {**frame_params(frame, h, home1),
                                                                     **(params or {})})  # type: ignore[arg-type]  # fmt: skip
            proc = apx.start_arducopter(binary, first_instance + i, folder / "sitl", h, [own], sysids[i], model="+",
                                        extra_args=VICON_ARGS if frame == "mocap" else ())  # fmt: skip
            copters.append(ReferenceCopter(i, first_instance + i, sysids[i], h, folder / "sitl", proc))
        conns: list[Any] = []
        try:
            for c in copters:
                conns.append(apx.connect(c.instance))
            if frame == "mocap":
                set_origins(conns, [c.sysid for c in copters], [c.proc for c in copters], home1)  # type: ignore[arg-type]
            for c, conn in zip(copters, conns, strict=True):
                apx.wait_ready(conn, c.sysid, c.proc, READY_TIMEOUT_S)
        finally:
            for conn in conns:
                conn.close()  # SERIAL0 takes one client: the controller's
    except BaseException:
        stop_reference_copters(copters)
        raise
    return copters


def set_origins(
    conns: list[Any], sysids: list[int], procs: list[subprocess.Popen[bytes]], origin: tuple[float, float, float],
    timeout_s: float = 60.0,
) -> None:  # fmt: skip
    """SET_GPS_GLOBAL_ORIGIN to every instance at once (and SYSTEM_TIME: without a GPS nothing else gives
    ArduPilot the time), every 0.5 s until each EKF echoes it in GPS_GLOBAL_ORIGIN. All together: an EKF that
    initialises on the motion capture before its origin arrives kept a height datum 1 m off (its stand) in
    one of three plant boots when they were set one after the other. RuntimeError if a process exits,
    TimeoutError after ``timeout_s``."""
    lat_e7, lon_e7, alt_mm = round(origin[0] * 1e7), round(origin[1] * 1e7), round(origin[2] * 1e3)
    deadline = time.monotonic() + timeout_s
    next_send = 0.0
    done: set[int] = set()
    while len(done) < len(conns):
        for sysid, proc in zip(sysids, procs, strict=True):
            if proc.poll() is not None:
                raise RuntimeError(f"arducopter (system {sysid}) exited with {proc.returncode}")
        now = time.monotonic()
        if now > deadline:
            missing = [s for s in sysids if s not in done]
            raise TimeoutError(f"ArduCopter system(s) {missing} did not take the EKF origin in {timeout_s:g} s")
        if now >= next_send:
            for conn, sysid in zip(conns, sysids, strict=True):
                if sysid not in done:
                    conn.mav.system_time_send(int(time.time() * 1e6), 0)
                    conn.mav.set_gps_global_origin_send(sysid, lat_e7, lon_e7, alt_mm, 0)
            next_send = now + 0.5
        for conn, sysid in zip(conns, sysids, strict=True):
            m = conn.recv_match(type="GPS_GLOBAL_ORIGIN", blocking=False)
            if m is not None and m.get_srcSystem() == sysid and abs(m.latitude - lat_e7) <= 1:
                done.add(sysid)
        time.sleep(0.01)


def stop_reference_copters(copters: list[ReferenceCopter]) -> None:
    """Each instance by its own process group (SIGTERM, then SIGKILL)."""
    for c in copters:
        apx.stop_arducopter(c.proc)


def instance_ports_free(first_instance: int, n: int) -> bool:
    """Are the SERIAL0 ports of instances ``first_instance`` .. + n - 1 free (nobody else's SITL there)?"""
    return all(port_free(apx.SERIAL0_BASE + 10 * (first_instance + i)) for i in range(n))


def dataflash_logs(c: ReferenceCopter) -> list[Path]:
    """The instance's dataflash logs, oldest first."""
    return sorted((c.folder / "logs").glob("*.BIN"))
