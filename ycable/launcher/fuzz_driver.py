"""Malformed inputs into every input of a running SITL (bench/fuzz_inputs.py, bench/fuzz_offboard.py,
tests/test_sitl.py).

One :class:`Sender` thread per input. The lockstep SITL (``start_fuzzers``): a second TCP client on each
vehicle's HIL port, each flight stack's GCS link (sent from the GCS port, where the stacks send), each
API link, and a third Zenoh session on each vehicle's state key. The offboard path
(``start_offboard_fuzzers``): each simulated vehicle's port and each controller's autopilot link. The
inputs come from :mod:`ycable.launcher.fuzz`, seeded.
"""

from __future__ import annotations

import re
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from ycable.launcher.fuzz import MavlinkFuzzer, PeerFuzzer
from ycable.launcher.sitl import SitlRun
from zenoh_link.peer_link import ZenohConfig, key_state

HOST = "127.0.0.1"
HIL_FRAMES_PER_SEND = 8
CONNECTED = re.compile(r"connected to the plant")  # a flight stack's log: its HIL link is up
ENGAGED = re.compile(r"formation engaged")  # vehicle 1's controller log: both in OFFBOARD, the mission started


class Sender(threading.Thread):
    """Sends ``count`` inputs made by ``make`` with ``send``; counts them and the time it took."""

    def __init__(self, name: str, count: int, make: Callable[[], bytes], send: Callable[[bytes], None],
                 stop: threading.Event, rate_hz: float | None = None) -> None:  # fmt: skip
        """``rate_hz``: at most this many inputs a second (None: as fast as the socket takes them)."""
        super().__init__(name=name, daemon=True)
        self.count, self.make, self.send_one, self.stop_event = count, make, send, stop
        self.period_s = 1.0 / rate_hz if rate_hz else 0.0
        self.sent = 0
        self.errors = 0
        self.wall_s = 0.0

    def run(self) -> None:
        t0 = time.perf_counter()
        while self.sent < self.count and not self.stop_event.is_set():
            if self.period_s:
                ahead = t0 + self.sent * self.period_s - time.perf_counter()
                if ahead > 0:
                    time.sleep(ahead)
            try:
                self.send_one(self.make())
                self.sent += 1
            except BlockingIOError:
                time.sleep(0.0005)  # the socket's buffer is full: the link is busy (counted as not sent)
            except OSError:
                self.errors += 1
                if self.errors > 1000:
                    break  # the run ended and closed its side
        self.wall_s = time.perf_counter() - t0


def gcs_sources(port: int, timeout_s: float = 30.0) -> tuple[socket.socket, list[tuple[str, int]]]:
    """Listen where the flight stacks send their GCS links; the two source addresses heard first."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((HOST, port))
    sock.settimeout(0.5)
    seen: list[tuple[str, int]] = []
    deadline = time.monotonic() + timeout_s
    while len(seen) < 2 and time.monotonic() < deadline:
        try:
            _, addr = sock.recvfrom(65535)
        except TimeoutError:
            continue
        if addr not in seen:
            seen.append(addr)
    sock.setblocking(False)
    return sock, seen


def start_fuzzers(
    run: SitlRun, count: int, seed: int, stop: threading.Event, senders: list[Sender], keep: list[Any]
) -> None:
    """One started Sender per input of ``run`` (module docstring); the sockets and session go into ``keep``
    (close them after the run)."""
    s = run.sitl
    gsock, gcs = gcs_sources(s.gcs_port)
    keep.append(gsock)
    for i, addr in enumerate(sorted(gcs, key=lambda a: a[1])):
        fz = MavlinkFuzzer(seed + 10 + i)
        senders.append(Sender(f"gcs{i + 1}", count, fz.next, lambda d, a=addr: gsock.sendto(d, a), stop))
    for i in (0, 1):
        usock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        usock.setblocking(False)
        keep.append(usock)
        fz = MavlinkFuzzer(seed + 20 + i)
        api = (HOST, s.api_local_ports[i])
        senders.append(Sender(f"api{i + 1}", count, fz.next, lambda d, u=usock, a=api: u.sendto(d, a), stop))
        tsock = socket.create_connection((HOST, s.hil_ports[i]), timeout=10)
        tsock.setblocking(False)
        keep.append(tsock)
        hz = MavlinkFuzzer(seed + 30 + i)

        def chunk(hz: MavlinkFuzzer = hz) -> bytes:
            return b"".join(hz.next() for _ in range(HIL_FRAMES_PER_SEND))

        senders.append(Sender(f"hil{i + 1}", count // HIL_FRAMES_PER_SEND, chunk,
                              lambda d, t=tsock: t.sendall(d), stop))  # fmt: skip
    third = ZenohConfig(formation=s.formation, mode="peer", connect=[f"tcp/{HOST}:{p}" for p in s.zenoh_ports])
    session = zenoh.open(third.to_zenoh())
    keep.append(session)
    for v in (1, 2):
        pub = session.declare_publisher(key_state(s.formation, v))
        pf = PeerFuzzer(seed + 40 + v, v)
        senders.append(Sender(f"zenoh{v}", count, pf.next, pub.put, stop))
    for t in senders:
        t.start()


def once_logged(run: SitlRun, child: str, pattern: re.Pattern[str], action: Callable[[], None]) -> None:
    """Call ``action`` on a thread of its own once ``child``'s log matches ``pattern``, without holding up
    the launcher."""

    def go() -> None:
        log = run.child(child).stderr_path
        while not (log.is_file() and pattern.search(log.read_text())):
            time.sleep(0.02)
        action()

    threading.Thread(target=go, daemon=True).start()


def once_connected(run: SitlRun, action: Callable[[], None]) -> None:
    """``action`` once the flight stacks are connected to the plant (the HIL and Zenoh links are up then)."""
    once_logged(run, "flightstack0", CONNECTED, action)


def start_offboard_fuzzers(
    run: SitlRun,
    count: int,
    seed: int,
    stop: threading.Event,
    senders: list[Sender],
    keep: list[Any],
    rate_hz: float | None = None,
) -> None:
    """The offboard path's inputs (``ycable sitl --offboard``): each simulated vehicle's port and each
    controller's autopilot link (its udpin port), one started Sender each."""
    s = run.sitl
    for i in (0, 1):
        for name, port, offset in (
            ("vehicle", s.api_local_ports[i], 50),
            ("autopilot_link", s.api_remote_ports[i], 60),
        ):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setblocking(False)
            keep.append(sock)
            fz = MavlinkFuzzer(seed + offset + i)
            senders.append(Sender(f"{name}{i + 1}", count, fz.next,
                                  lambda d, u=sock, a=(HOST, port): u.sendto(d, a), stop, rate_hz))  # fmt: skip
    for t in senders:
        t.start()


def once_engaged(run: SitlRun, action: Callable[[], None]) -> None:
    """``action`` once the offboard formation is engaged (vehicle 1's controller has started the mission): a
    flood before it only stretches the take-off past the launcher's margin."""
    once_logged(run, "offboard1", ENGAGED, action)
