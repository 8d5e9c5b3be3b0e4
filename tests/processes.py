"""Real processes for the integration tests: start them on free ports, stop them by their own pids."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ground.config_file import CONFIG_DIR
from ycable.launcher.children import free_ports
from ycable.launcher.secure_configs import secure_configs

REPO = Path(__file__).resolve().parents[1]
N_PORTS = 9  # sitl.toml's ports of one run (SitlConfig.all_ports)


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """Ctrl-C (the processes' clean stop), then SIGKILL if it does not end in ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    return proc.returncode


@dataclass
class VehicleProcess:
    proc: subprocess.Popen[bytes]
    ports: list[int]
    out: Path
    stderr_path: Path

    def log(self) -> str:
        return self.stderr_path.read_text(errors="replace")[-3000:]


@contextmanager
def vehicle_mode_plant(
    tmp_path: Path, com_of_loss_t_s: float, duration_s: float = 120.0, exact_estimate: bool = True
) -> Iterator[VehicleProcess]:
    """``ycable plant scenario1 --vehicle-mode`` on free ports, stopped whatever happens.

    ``exact_estimate`` (the default here): the vehicles report their true state, so a test can compare
    the telemetry it reads with known positions; without it they carry sim_estimate.toml's EKF error."""
    ports = free_ports(N_PORTS)
    out, stderr_path = tmp_path / "run", tmp_path / "plant.stderr.log"
    argv = [sys.executable, "-m", "ycable", "plant", "scenario1", "--out", str(out), "--vehicle-mode", "--duration",
            str(duration_s), "--com-of-loss-t", str(com_of_loss_t_s), "--ports", ",".join(map(str, ports)),
            *(["--exact-estimate"] if exact_estimate else [])]  # fmt: skip
    with stderr_path.open("wb") as err:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        yield VehicleProcess(proc, ports, out, stderr_path)
    finally:
        stop(proc)


def serve_fakes(server: Any, fakes: list[Any], lockstep_error: type[BaseException]
                ) -> tuple[dict[str, object], BaseException | None]:  # fmt: skip
    """Run a plant server against scripted autopilots, each on its own thread: the server's stats, or the
    lockstep error it raised; the server is closed and every fake stopped and joined, whatever happened."""
    threads = [threading.Thread(target=f.run, daemon=True) for f in fakes]
    for t in threads:
        t.start()
    err: BaseException | None = None
    stats: dict[str, object] = {}
    try:
        stats = server.run()
    except lockstep_error as exc:
        err = exc
    finally:
        server.close()
        for f in fakes:
            f.stop.set()
        for t in threads:
            t.join(2.0)
    return stats, err


def signed_config_dir(tmp: Path, tls: bool = False) -> tuple[Path, str]:
    """configs/ copied into ``tmp`` with signing on (and, with ``tls``, the Zenoh link over mutual TLS);
    (the folder, the passphrase)."""
    cfg = tmp / "configs"
    shutil.copytree(CONFIG_DIR, cfg)
    return cfg, secure_configs(cfg, tls=tls)
