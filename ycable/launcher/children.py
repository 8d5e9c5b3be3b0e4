"""The processes of a run: start each with its log file, pin them to the CPUs, stop them all.

Shared by the launchers (:mod:`ycable.launcher.sitl`, :mod:`ycable.launcher.sitl_offboard`) and the
tests that start processes. Each child's stdout and stderr go to ``<name>.stderr.log`` in the run
folder, in a session of its own, so a stop reaches it and its children and nothing is left behind.
"""

from __future__ import annotations

import logging
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

log = logging.getLogger("ycable.launcher")
T = TypeVar("T")

STOP_GRACE_S = 3.0  # SIGTERM -> SIGKILL
FAIL_GRACE_S = 0.5  # after one process fails, the others get this long to notice and log it
TAIL_LINES = 12


class SitlError(RuntimeError):
    """A SITL process failed; the message names it and quotes its last stderr lines."""


EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
PORT_FLOOR = 20000  # free_ports picks from [PORT_FLOOR, the ephemeral range's start): no well-known, no defaults
PORT_IN_USE = "Address already in use"  # what Python (errno 98) and Zenoh (os error 98) both print
PORT_ATTEMPTS = 3


def ephemeral_range() -> tuple[int, int]:
    """The kernel's range for sockets bound to port 0 (Linux's default where the file cannot be read)."""
    try:
        lo, hi = (int(v) for v in EPHEMERAL_RANGE_FILE.read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_ports(n: int, host: str = "127.0.0.1", candidates: Iterable[int] | None = None) -> list[int]:
    """n distinct ports free right now for both TCP and UDP (the runs use both kinds), each held bound
    while the others are chosen.

    They are drawn at random below the kernel's ephemeral range, so no socket anyone binds to port 0
    (every client connection, every test's own server) can take one between this check and our child's
    bind; two launchers choosing at once can still meet, which ``retry_on_port_clash`` absorbs.
    ``candidates`` (tests) replaces the random draw.
    """
    if candidates is None:
        lo = ephemeral_range()[0]
        pool = list(range(PORT_FLOOR, lo)) if lo - PORT_FLOOR >= 4 * n else list(range(1024, 65536))
        random.SystemRandom().shuffle(pool)
        candidates = pool
    held: list[socket.socket] = []
    ports: list[int] = []
    try:
        for port in candidates:
            if len(ports) == n:
                break
            pair = []
            try:
                for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
                    sock = socket.socket(socket.AF_INET, kind)
                    pair.append(sock)
                    sock.bind((host, port))
            except OSError:
                for sock in pair:
                    sock.close()
                continue
            held += pair
            ports.append(port)
    finally:
        for sock in held:
            sock.close()
    if len(ports) < n:
        raise SitlError(f"only {len(ports)} of {n} ports free for both TCP and UDP on {host}")
    return ports


def retry_on_port_clash(run: Callable[[], T], attempts: int = PORT_ATTEMPTS) -> T:
    """``run()`` again (it must choose its ports afresh) when a child failed because a port it was given
    had been taken meanwhile (the message quotes the child's stderr); any other failure goes up at once."""
    for attempt in range(1, attempts + 1):
        try:
            return run()
        except SitlError as exc:
            if PORT_IN_USE not in str(exc) or attempt == attempts:
                raise
            log.warning("a port of the run was taken before its process bound it; new ports (attempt %d of %d)",
                        attempt + 1, attempts)  # fmt: skip
    raise AssertionError("unreachable")


def port_free(port: int, kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1") -> bool:
    """Nobody has ``port`` bound (TCP: with SO_REUSEADDR, so connections lingering in TIME_WAIT do not count)."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def offboard_argv(i: int, args: list[str], duration_s: float | None) -> list[str]:
    """``ycable offboard --instance i ARGS`` as a launcher runs it: the mission duration if given, and vehicle 1
    (it keeps the mission clock) exits when the mission is flown."""
    argv = [*ycable_argv("offboard", "--instance", str(i)), *args]
    if duration_s is not None:
        argv += ["--duration", repr(duration_s)]
    if i == 0:
        argv.append("--exit-at-end")
    return argv


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    stderr_path: Path
    returncode: int | None = None

    def tail(self, n: int = TAIL_LINES) -> str:
        try:
            lines = self.stderr_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def spawn(name: str, argv: list[str], out_dir: Path) -> Child:
    err_path = out_dir / f"{name}.stderr.log"
    err = err_path.open("wb")
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=err, stderr=err, start_new_session=True)
    err.close()
    return Child(name, proc, err_path)


def pin(children: list[Child]) -> None:
    """Spread the processes over the CPUs: the plant shares CPU 0 with vehicle 1's stack (it is idle
    while the stacks compute) and vehicle 2's stack gets CPU 1, so the two stacks run in parallel
    instead of preempting the plant between its two sends. Timing only; results never depend on it."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < 2:
        return
    plan = {"plant": cpus[0], "flightstack0": cpus[0], "flightstack1": cpus[1]}
    for c in children:
        try:
            os.sched_setaffinity(c.proc.pid, {plan[c.name]})
        except OSError:
            pass


def stop_all(children: list[Child]) -> None:
    """SIGTERM, then SIGKILL after a grace period: no orphans, no ports left bound."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for c in children:
        try:
            c.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
        c.returncode = c.proc.returncode


def stop_group(proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """SIGTERM to the process group of ``proc`` (started with ``start_new_session``: its leader), SIGKILL after
    ``timeout_s``: the autopilots' own threads and children go with it."""
    if proc.poll() is not None:
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout_s)
            return
        except subprocess.TimeoutExpired:
            continue


def interrupt(c: Child, timeout_s: float) -> None:
    """Ctrl-C one process (its clean exit: hand back, write records); SIGTERM/SIGKILL if it hangs."""
    if c.proc.poll() is None:
        c.proc.send_signal(signal.SIGINT)
        try:
            c.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            stop_all([c])
    c.returncode = c.proc.returncode


def ycable_argv(*args: str) -> list[str]:
    """The command line of ``ycable ARGS`` run by this interpreter (``python -m ycable``)."""
    return [sys.executable, "-m", "ycable", *args]
