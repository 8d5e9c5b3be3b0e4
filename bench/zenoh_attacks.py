"""Issue 13's attack table for the inter-vehicle Zenoh link: each attack, TLS (with access control) off and on.

Usage: .venv/bin/python bench/zenoh_attacks.py

Two ZenohPeerLinks (vehicles 1 and 2, peer mode on loopback) exchange packets; an attacker's session on
the same network connects to both and tries: to put a well-formed packet on vehicle 1's key (vehicle 2
would fly to where it says vehicle 1 is), to read vehicle 1's packets, and to keep vehicle 1 "alive"
with a liveliness token of its own, once without a certificate (or with another CA's) and once with a
copy of vehicle 2's certificate. Prints what got through.
"""

from __future__ import annotations

import logging
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import zenoh

from ground.peer_packet import PeerPacket
from ycable.launcher.children import free_ports
from zenoh_link.certs import make_formation_certs
from zenoh_link.codec import encode
from zenoh_link.peer_link import ZenohConfig, ZenohPeerLink, key_alive, key_state, peer_endpoints
from zenoh_link.security import tls_settings

SETTLE_S = 1.5


def forged(seq: int) -> bytes:
    """A well-formed packet of vehicle 1, 5 m away from where it is."""
    return encode(PeerPacket(1, seq, seq * 0.02, np.array([0.0, 5.0, 0.0, -2.0]), np.zeros(4), np.zeros(4),
                             np.array([1.0, 0.0, 0.0])))  # fmt: skip


def attacker(endpoints: list[str], tls: dict | None) -> zenoh.Session:
    """A third session connecting to ``endpoints`` (with ``tls``: mutual-TLS settings, else plain)."""
    extra = {} if tls is None else {"transport/link/tls": tls}
    return zenoh.open(ZenohConfig(formation="x", mode="peer", connect=endpoints, extra=extra).to_zenoh())


def trial(secured: bool, who: str, certs: Path, stranger: Path) -> dict[str, str]:
    base = free_ports(1)[0]
    c1, c2 = peer_endpoints(base, formation=f"b{uuid.uuid4().hex[:8]}", tls_dir=certs if secured else None)
    a = ZenohPeerLink(1, c1)
    b = ZenohPeerLink(2, c2)
    try:
        assert a.wait_for_peer(10.0) and b.wait_for_peer(10.0)
        endpoints = c1.listen + c2.listen
        tls = None
        if who == "vehicle 2's certificate":
            tls = tls_settings(certs, "vehicle2")
        elif secured:  # the best an outsider has: a certificate of its own CA
            tls = tls_settings(stranger, "vehicle1")
        if tls is None:
            endpoints = [e.replace("tls/", "tcp/") for e in endpoints]
        read: list[bytes] = []
        with attacker(endpoints, tls) as atk:
            atk.declare_subscriber(key_state(c1.formation, 1), lambda s: read.append(bytes(s.payload.to_bytes())))
            atk.liveliness().declare_token(key_alive(c1.formation, 1))
            time.sleep(SETTLE_S)
            for k in range(20):
                atk.put(key_state(c1.formation, 1), forged(1000 + k))
            time.sleep(0.5)
            forged_accepted = b.stats()["accepted"]  # vehicle 1 has sent nothing yet: all of these are forged
            for k in range(20):
                a.publish(PeerPacket(1, k, k * 0.02))
            time.sleep(0.5)
            a.close()
            deadline = time.monotonic() + 3.0
            while b.peer_alive and time.monotonic() < deadline:
                time.sleep(0.01)
            kept_alive = b.peer_alive
        theirs = [
            r for r in read if r[3:4] == b"\x01" and len(r) > 20 and r not in {forged(1000 + k) for k in range(20)}
        ]
        return {
            "forged packets accepted by vehicle 2": f"{forged_accepted} of 20",
            "vehicle 1's packets read": f"{len(theirs)} of 20",
            "vehicle 1 kept alive after it left": "yes" if kept_alive else "no",
        }
    finally:
        a.close()
        b.close()


def main() -> None:
    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        certs, stranger = Path(tmp) / "certs", Path(tmp) / "stranger"
        make_formation_certs(certs)
        make_formation_certs(stranger)
        print("| attacker | TLS + access control | forged packets accepted by vehicle 2 | vehicle 1's packets read "
              "| vehicle 1 kept alive after it left |")  # fmt: skip
        print("|---|---|---|---|---|")
        for who in ("no formation certificate", "vehicle 2's certificate"):
            for secured in (False, True):
                if who == "vehicle 2's certificate" and not secured:
                    continue  # without TLS there are no certificates: the row above is that case
                r = trial(secured, who, certs, stranger)
                print(f"| {who} | {'on' if secured else 'off'} | " + " | ".join(r.values()) + " |")


if __name__ == "__main__":
    main()
