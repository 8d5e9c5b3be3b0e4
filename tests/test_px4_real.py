"""Against real PX4 v1.16 SITL (SIH): what ``ycable offboard``'s autopilot link reads from a real PX4.

Skipped, with the reason, where no build is found (``YCABLE_PX4_DIR``: tests/px4_sitl.py). Each test
starts its own PX4 instance in its own folder and stops it by its own process group.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from px4_sitl import SKIP_REASON, px4_dir, px4_sih

from flightstack.autopilot_checks import check
from flightstack.telemetry_monitor import TelemetryMonitor
from ground.config import load_vehicle
from ground.offboard_config import load_offboard
from mavlink_bridge.autopilot import Dialect
from ycable.offboard.autopilot_link import AutopilotLink

pytestmark = [
    pytest.mark.processes,  # real PX4 processes
    pytest.mark.skipif(px4_dir() is None, reason=SKIP_REASON),
]
HOST = "127.0.0.1"
READ_TIMEOUT_S = 20.0  # PX4 answers within milliseconds; generous for a loaded machine


def _link(tmp_path: Path, port: int, events: list[tuple[str, str]]) -> AutopilotLink:
    ocfg = load_offboard()
    tel = TelemetryMonitor(dict(ocfg.stream_rates_hz), ocfg.stale_timeout_s, ocfg.rate_window_s,
                           ocfg.min_rate_fraction, ocfg.max_position_jump_m, ocfg.max_bad_samples)  # fmt: skip
    return AutopilotLink(1, f"udpin:{HOST}:{port}", Dialect("px4"), 1, ocfg, tel, tmp_path / "link.tlog",
                         lambda level, text: events.append((level, text)), lambda sev, text: None,
                         lambda ok, result: None)  # fmt: skip


def _read(link: AutopilotLink) -> str:
    t0 = time.monotonic()
    state = "pending"
    while time.monotonic() - t0 < READ_TIMEOUT_S:
        now = time.monotonic() - t0
        link.drain(now)
        link.request_home(now)
        state = link.read_params(now)
        if state != "pending" and link.home_ned_m is not None:
            break
        time.sleep(0.01)
    return state


@pytest.mark.parametrize("loss_t_s", [None, 5.0])
def test_the_safety_parameters_of_a_real_px4_are_read_and_judged(tmp_path: Path, loss_t_s: float | None) -> None:
    """Stock PX4: COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0 (an INT32, sent byte-wise), MPC_THR_HOVER 0.5: accepted.
    COM_OF_LOSS_T set to 5 s: refused. Its home (HOME_POSITION) is where it stands, on the ground."""
    params = None if loss_t_s is None else {"COM_OF_LOSS_T": loss_t_s}
    with px4_sih(1, tmp_path, params=params) as (px4,):
        port = px4.mav.port.getsockname()[1]
        px4.mav.close()  # our autopilot link takes the offboard port
        events: list[tuple[str, str]] = []
        link = _link(tmp_path, port, events)
        try:
            assert _read(link) == "read", (link.params, px4.log())
            assert link.target == (1, 1) and link.dialect.name == "px4"
            assert link.params == pytest.approx(
                {"COM_OF_LOSS_T": loss_t_s or 1.0, "COM_OBL_RC_ACT": 0.0, "MPC_THR_HOVER": 0.5}
            )
            assert link.home_ned_m is not None and abs(link.home_ned_m[2]) < 0.5  # on the ground, at the origin
        finally:
            link.close()
    ocfg = load_offboard()
    refusals, warnings = check("px4", link.params, ocfg, ocfg.hover_thrust_for(load_vehicle()), "thrust")
    if loss_t_s is None:
        assert refusals == []
        assert len(warnings) == 1 and "MPC_THR_HOVER 0.500" in warnings[0]  # SIH's airframe is not ours
    else:
        assert len(refusals) == 1 and "COM_OF_LOSS_T 5 s" in refusals[0]
