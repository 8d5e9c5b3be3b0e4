"""Samples lost by the Zenoh peer link in the lockstep exchange, with zenoh's drop policy and with blocking.

Usage: .venv/bin/python bench/zenoh_loss.py [--runs 300] [--ticks 200] [--work-us 50] [--hogs 1]
Each run opens a fresh pair of peer-mode links on loopback, and two threads play the SITL rule: publish
tick k, then wait for the peer's packet of tick k-1, with ``--work-us`` of Python work per tick (a
flight-stack tick) and ``--hogs`` busy processes alongside (a loaded CI machine). A sample zenoh
dropped shows as a packet that never arrived. The SITL flight stacks use the blocking policy
(``ycable.harness.flightstack_process.zenoh_config``); ``ycable offboard`` keeps the drop policy.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import socket
import threading
import time

from ground.peer_packet import PeerPacket
from zenoh_link.peer_link import ZenohPeerLink, peer_endpoints


def free_base_port() -> int:
    """A port p with p+1 also free (what peer_endpoints needs)."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            p = int(s.getsockname()[1])
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", p + 1))
            return p
        except OSError:
            continue


def busy(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def hog() -> None:
    while True:
        pass


def one_run(block: bool, n_ticks: int, run: int, work_us: float) -> tuple[int, int]:
    """(packets sent, packets that never arrived) of one lockstep run."""
    c1, c2 = peer_endpoints(free_base_port(), formation=f"bench{run}", block_when_congested=block)
    with ZenohPeerLink(1, c1) as a, ZenohPeerLink(2, c2) as b:
        if not (a.wait_for_peer(5.0) and b.wait_for_peer(5.0)):
            raise RuntimeError("the links did not see each other")
        lost = [0, 0]

        def vehicle(link: ZenohPeerLink) -> None:
            pkt = PeerPacket(link.vehicle_id, -1)
            link.publish(pkt)
            for k in range(n_ticks):
                pkt.seq, pkt.t_s = k, 0.004 * k
                busy(work_us)
                link.publish(pkt)
                if link.receive(k - 1) is None:
                    lost[link.vehicle_id - 1] += 1

        threads = [threading.Thread(target=vehicle, args=(link,)) for link in (a, b)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60.0)
        return 2 * (n_ticks + 1), sum(lost)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--work-us", type=float, default=50.0)
    ap.add_argument("--hogs", type=int, default=1)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the links log every peer loss at teardown
    hogs = [multiprocessing.Process(target=hog, daemon=True) for _ in range(args.hogs)]
    for h in hogs:
        h.start()
    try:
        measure(args)
    finally:
        for h in hogs:
            h.terminate()


def measure(args: argparse.Namespace) -> None:
    for block in (False, True):
        t0 = time.perf_counter()
        sent = lost = bad_runs = 0
        for run in range(args.runs):
            s, lo = one_run(block, args.ticks, run, args.work_us)
            sent, lost, bad_runs = sent + s, lost + lo, bad_runs + (lo > 0)
        policy = "block (SITL)" if block else "drop (offboard)"
        rate = f"1 in {sent / lost:,.0f}" if lost else "none"
        print(f"{policy:16s} {args.hogs} hogs, {args.work_us:g} us/tick: {args.runs} runs, {sent} packets: "
              f"{lost} lost ({rate}), {bad_runs} runs with a loss, {time.perf_counter() - t0:.1f} s")  # fmt: skip


if __name__ == "__main__":
    main()
