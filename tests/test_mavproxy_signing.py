"""MAVProxy's ``signing`` module, the outside client the issue names, against a SITL whose links sign
(``[signing] key_file`` in sitl.toml): with the formation's passphrase (``signing key``) MAVProxy gets both
vehicles' whole parameter lists, as without signing (tests/test_mavproxy.py); a second MAVProxy on
vehicle 1's API link without the key still hears the signed HEARTBEATs (signing authenticates, it does
not encrypt) but none of its requests is answered, and each is counted as refused."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from processes import signed_config_dir
from test_mavproxy import DURATION_S, PARM_FILES, SPEED, heartbeats, saved_parm_files, start_mavproxy, stop

from ground.signing_key import key_from_passphrase
from ycable.launcher.sitl import SitlRun, run_sitl

pytestmark = pytest.mark.processes


def test_mavproxy_with_the_key_loads_both_lists_and_one_without_it_is_refused(tmp_path: Path) -> None:
    cfg, passphrase = signed_config_dir(tmp_path)
    keyed, unkeyed = tmp_path / "keyed", tmp_path / "unkeyed"
    keyed.mkdir()
    unkeyed.mkdir()
    procs: list = []

    def watch() -> None:
        deadline = time.monotonic() + DURATION_S / SPEED + 30.0
        while time.monotonic() < deadline and saved_parm_files(keyed) < set(PARM_FILES.values()):
            time.sleep(0.1)
        for p in procs:
            stop(p)

    def on_started(run: SitlRun) -> None:
        # MAVProxy's --cmd runs before any link traffic: the key is set up on the link before the first message
        procs.append(start_mavproxy(run.sitl.gcs_port, keyed, f"module load signing; signing key {passphrase}; "))
        procs.append(start_mavproxy(run.sitl.api_remote_ports[0], unkeyed))
        threading.Thread(target=watch, daemon=True).start()

    try:
        res = run_sitl("scenario4", tmp_path / "run", duration_s=DURATION_S, realtime=True, speed=SPEED,
                       config_dir=cfg, on_started=on_started)  # fmt: skip
    finally:
        for p in procs:
            stop(p)
    assert saved_parm_files(keyed) == set(PARM_FILES.values()), (keyed / "mavproxy.out").read_text()[-2000:]
    assert set(heartbeats(unkeyed / "state" / "mav.tlog")) == {1}  # it hears vehicle 1's signed HEARTBEATs ...
    assert not saved_parm_files(unkeyed)  # ... and gets no parameter
    v1 = json.loads((tmp_path / "run" / "vehicle1_stats.json").read_text())
    assert v1["api"]["signing_unsigned"] > 0 and v1["api"]["signing_accepted"] == 0
    assert v1["gcs"]["signing_accepted"] > 0 and v1["gcs"]["signing_bad_signature"] == 0
    key = key_from_passphrase(passphrase)
    for f in (tmp_path / "run").iterdir():  # no log, tlog or stats file of the run holds the key or its passphrase
        data = f.read_bytes()
        assert key not in data and passphrase.encode() not in data, f.name
    assert res.summary["all_finite"]
