"""Real PX4 SITL (SIH, the simulator inside PX4) for the tests and benches: start, wait until armable, stop.

The tests that fly real PX4 need a PX4 v1.16 checkout built with ``make px4_sitl_default``; the
environment variable ``YCABLE_PX4_DIR`` names it, and without it they skip::

    pytestmark = pytest.mark.skipif(px4_dir() is None, reason=SKIP_REASON)

``px4_sih(n, work_dir)`` starts instances 0..n-1 of ``sihsim_quadx`` (``PX4_SIM_MODEL=sihsim_quadx
PX4_SIMULATOR=sihsim px4 -i N -d etc``), each in its own empty folder ``work_dir/px4_N``, so each boots
on stock parameters and leaves its log, ``parameters.bson`` and ``.ulg`` there. PX4's ports, per
instance N (``ROMFS/.../px4-rc.mavlink``), all on 127.0.0.1:

* offboard/API link: PX4 sends from UDP 14580+N to 14540+N ("onboard" stream set) and answers
  whoever sends to 14580+N; the handle's ``mav`` listens on ``udpin:127.0.0.1:14540+N``;
* GCS link: 18570+N to 14550; SIH ground truth (HIL_STATE_QUATERNION, 25 Hz): 19450+N to 19410+N.

An instance is ready when (1) it sends a HEARTBEAT from system N+1 on its offboard link and (2)
SYS_STATUS has MAV_SYS_STATUS_PREARM_CHECK in ``onboard_control_sensors_health`` and LOCAL_POSITION_NED
arrives. (2) is what "the estimator is ready" means: LOCAL_POSITION_NED streams from boot, long
before EKF2 has a position (it has none until its GPS checks pass); the PREARM_CHECK bit is
commander's "armable in the current mode" (the boot mode is AUTO.LOITER, which needs a valid local
position), set about 4-5 s after start, when the log says "Ready for takeoff!". ESTIMATOR_STATUS
flags reach 0x3ff a little earlier, but they say nothing about the other arming checks.

SIH runs in lockstep: PX4's clock (``time_boot_ms``) is simulation time, paced to wall time at 1x
but not locked to it; map host times onto it with TIMESYNC or the echo of a setpoint, never by
assuming the two clocks run together. Stopping: SIGTERM to the instance's own process group, SIGKILL
after ``STOP_TIMEOUT_S``, then the ``/tmp/px4-sock-N`` file it leaves is removed. A test that uses this
must be marked ``processes`` (tests/conftest.py): it starts processes and opens sockets.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from ground.geodesy import ned_from_geodetic
from ycable.launcher.px4_process import (  # noqa: F401  (re-exported for the tests and benches)
    GCS_COMPID,
    GCS_SYSID,
    OFFBOARD_PORT_BASE,
    PX4_DIR_ENV,
    SIM_MODEL,
    SKIP_REASON,
    Px4Instance,
    boot_env,
    px4_binary,
    px4_dir,
    start_px4,
    stop_instance,
    wait_ready,
)


def _start(
    root: Path, instance: int, work_dir: Path, stack: ExitStack, boot_params: Mapping[str, float] | None = None
) -> Px4Instance:
    """Start instance ``instance`` in ``work_dir/px4_<instance>`` (connection first: no HEARTBEAT missed).

    ``boot_params`` are set by PX4's rcS before any module starts (``PX4_PARAM_<name>``), for those
    that need a reboot (EKF2_HGT_REF, EKF2_MAG_TYPE, ...) and SIH's home (SIH_LOC_LAT0/LON0/H0).
    """
    folder = work_dir / f"px4_{instance}"
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # as ycable's autopilot link: MAVLink 2 (ODOMETRY etc.)
        os.environ["MAVLINK20"] = "1"  # mavutil picks the wire version from this when it loads a dialect
        mavutil.set_dialect("ardupilotmega")
    mav = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{OFFBOARD_PORT_BASE + instance}", source_system=GCS_SYSID, source_component=GCS_COMPID
    )
    stack.callback(mav.close)
    mav.mav.robust_parsing = True
    log_path = folder / "px4.log"
    proc = start_px4(px4_binary(root), instance, folder, boot_env(SIM_MODEL, "sihsim", boot_params), log_path)
    stack.callback(stop_instance, proc, instance)
    return Px4Instance(instance, instance + 1, proc, folder, log_path, mav)


def sih_homes(lat_deg: float, lon_deg: float, alt_m: float, east_m: float) -> list[tuple[float, float, float]]:
    """Two SIH homes (SIH_LOC_LAT0, _LON0, _H0), the second ``east_m`` east of the first, as PX4 stores them:
    the parameters are float32, so both are float32 values and the second longitude is the float32 nearest
    ``east_m`` east (one step is about 7 cm here). The true offset: ned_from_geodetic of the two."""
    lat, lon0, alt = (float(np.float32(v)) for v in (lat_deg, lon_deg, alt_m))
    step = float(np.spacing(np.float32(lon0)))
    step_m = ned_from_geodetic(lat, lon0 + step, alt, lat, lon0, alt)[1]
    lon1 = float(np.float32(lon0) + np.float32(round(east_m / step_m) * step))
    return [(lat, lon0, alt), (lat, lon1, alt)]


@contextmanager
def px4_sih(
    n: int,
    work_dir: Path,
    *,
    params: dict[str, float] | None = None,
    timeout_s: float = 60.0,
    boot_params: Mapping[str, float] | Sequence[Mapping[str, float]] | None = None,
    first: int = 0,
) -> Iterator[list[Px4Instance]]:
    """Instances first..first+n-1 of PX4 SIH, each ready (armable) and with ``params`` set and confirmed.

    ``boot_params`` (one mapping for all, or one per instance) are set at boot, before "ready".

    Yields one :class:`Px4Instance` per instance (system id = instance + 1). Whatever happens, on
    exit the connections are closed and the processes stopped by their own process groups. An
    instance that exits or is not ready within ``timeout_s`` (from its start) raises with its log tail.
    """
    root = px4_dir()
    if root is None:
        raise RuntimeError(SKIP_REASON)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    with ExitStack() as stack:
        t_start = time.monotonic()
        per = [boot_params] * n if boot_params is None or isinstance(boot_params, Mapping) else list(boot_params)
        if len(per) != n:
            raise ValueError(f"boot_params: {len(per)} mappings for {n} instances")
        handles = [_start(root, first + i, Path(work_dir), stack, per[i]) for i in range(n)]  # all boot together
        for h in handles:
            wait_ready(h, t_start, timeout_s)
            for name, value in (params or {}).items():
                try:
                    h.set_param(name, value)
                except (TimeoutError, RuntimeError) as exc:
                    raise RuntimeError(f"{exc}; log tail:\n{h.log()}") from exc
        yield handles
