"""ZenohPeerLink over real zenoh sessions on loopback: delivery rule, validation, liveliness, timeouts.

Every test opens its own sessions on free ports and closes them; nothing is mocked.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from ground.peer_packet import PeerPacket
from zenoh_link.codec import PACKET_SIZE, VERSION, PacketError, decode, encode
from zenoh_link.peer_link import ZenohConfig, ZenohPeerLink, key_alive, key_state, peer_endpoints

pytestmark = pytest.mark.network  # real Zenoh sessions on loopback


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_pair() -> int:
    """A free port p with p+1 free too (what peer_endpoints needs)."""
    for _ in range(50):
        p = free_port()
        if p < 65535:
            with contextlib.suppress(OSError), socket.socket() as s:
                s.bind(("127.0.0.1", p + 1))
                return p
    raise RuntimeError("no free port pair")


def configs(**kwargs: object) -> tuple[ZenohConfig, ZenohConfig]:
    """Peer-mode configs of both vehicles on fresh ports, with a formation name of their own."""
    return peer_endpoints(free_port_pair(), formation=f"t{uuid.uuid4().hex[:8]}", **kwargs)


@contextlib.contextmanager
def link_pair(**kwargs: object) -> Iterator[tuple[ZenohPeerLink, ZenohPeerLink]]:
    c1, c2 = configs(**kwargs)
    with ZenohPeerLink(1, c1) as a, ZenohPeerLink(2, c2) as b:
        assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
        yield a, b


def packet(vid: int, seq: int) -> PeerPacket:
    """A deterministic packet, different for every (vid, seq), with awkward float64 values."""
    r = np.random.default_rng([vid, seq + 100])
    return PeerPacket(
        vid, seq, seq * 0.02 + 1e-17, r.normal(size=4) * 1e3, r.normal(size=4) / 3.0, r.normal(size=4) ** 7,
        np.array([1.2 + seq * 1e-9, math.pi, -0.0]),
    )  # fmt: skip


def assert_same(a: PeerPacket | None, b: PeerPacket) -> None:
    assert a is not None
    assert encode(a) == encode(b)  # bit-exact, every field


def wait_until(cond: object, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.001)
    return False


# ---------------------------------------------------------------------------------------------------
def test_keys_and_configs() -> None:
    assert key_state("f1", 2) == "ycable/f1/2/state"
    assert key_alive("f1", 1) == "ycable/f1/1/alive"
    for bad in ("", "a/b", "a*", "$x", "a b"):
        with pytest.raises(ValueError):
            key_state(bad, 1)
    c1, c2 = peer_endpoints(7450)
    assert (c1.listen, c1.connect) == (["tcp/127.0.0.1:7450"], [])
    assert (c2.listen, c2.connect) == (["tcp/127.0.0.1:7451"], ["tcp/127.0.0.1:7450"])
    assert c1.mode == c2.mode == "peer" and not c1.multicast_scouting and c1.receive_timeout_s == 2.0
    assert peer_endpoints(7450, host="::1")[1].connect == ["tcp/[::1]:7450"]
    z = c2.to_zenoh()
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7450"]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ValueError):
        ZenohConfig(mode="router")
    with pytest.raises(ValueError):
        ZenohConfig(mode="client")  # a client needs its router's endpoint
    with pytest.raises(ValueError):
        ZenohPeerLink(3, c1)


def test_receive_returns_exactly_what_was_published() -> None:
    with link_pair() as (a, b):
        for seq in (-1, 0, 1, 2, 3, 10):
            a.publish(packet(1, seq))
            b.publish(packet(2, seq))
            assert_same(b.receive(seq), packet(1, seq))
            assert_same(a.receive(seq), packet(2, seq))
        # the returned packet is the link's own, reused: one object, overwritten by each receive
        a.publish(packet(1, 11))
        r11 = b.receive(11)
        assert_same(r11, packet(1, 11))
        r10 = b.receive(10)
        assert r10 is r11
        assert_same(r10, packet(1, 10))
        # seq 3 shared its ring slot with 11: gone, and known to be gone (no wait)
        t0 = time.monotonic()
        assert b.receive(3) is None
        assert time.monotonic() - t0 < 0.05
        assert b.stats()["accepted"] == 7 and a.stats()["accepted"] == 6


def test_lockstep_delivery_rule_200_ticks() -> None:
    """Each vehicle in its own thread: publish tick k, then use the peer's packet of tick k-1.

    Lockstep links block when congested: with zenoh's drop policy this test lost a sample in about
    1 run of 100 on this 2-core machine (its tx task not scheduled within wait_before_drop), and so did
    the burst of 7 packets in the restart test below, see bench/zenoh_loss.py."""
    n_ticks = 200
    with link_pair() as (a, b):  # the default: lossless (blocking) links
        errors: list[str] = []

        def vehicle(link: ZenohPeerLink) -> None:
            link.publish(packet(link.vehicle_id, -1))  # the reset packet
            for k in range(n_ticks):
                link.publish(packet(link.vehicle_id, k))
                got = link.receive(k - 1)
                if got is None or encode(got) != encode(packet(link.peer_id, k - 1)):
                    errors.append(f"vehicle {link.vehicle_id} tick {k}: {got}")

        threads = [threading.Thread(target=vehicle, args=(link,)) for link in (a, b)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join(30.0)
        elapsed = time.perf_counter() - t0
        assert not errors, errors[:3]
        for link in (a, b):  # the last packet (tick n-1) is used by nobody: it may still be in flight
            assert wait_until(lambda link=link: link.stats()["accepted"] == n_ticks + 1)
            s = link.stats()
            assert s["timeouts"] == 0 and s["out_of_order"] == 0 and s["received"] == n_ticks + 1, s
        print(f"lockstep: {n_ticks} ticks in {elapsed * 1e3:.1f} ms ({elapsed / n_ticks * 1e6:.0f} us/tick)")


def test_garbage_from_a_third_session_is_rejected_and_counted() -> None:
    c1, c2 = configs()
    with ZenohPeerLink(1, c1) as a, ZenohPeerLink(2, c2) as b:
        assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
        raw_cfg = zenoh.Config()
        raw_cfg.insert_json5("mode", json.dumps("peer"))
        raw_cfg.insert_json5("listen/endpoints", "[]")
        raw_cfg.insert_json5("connect/endpoints", json.dumps(c1.listen))
        raw_cfg.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(raw_cfg) as raw:
            seen = threading.Event()
            # once vehicle 1's token is seen here, its subscriber (declared before) is known here too
            watch = raw.liveliness().declare_subscriber(key_alive(c1.formation, 1), lambda s: seen.set(), history=True)
            assert seen.wait(5.0)
            forger = raw.declare_publisher(key_state(c1.formation, 2))  # vehicle 2's key, as vehicle 1 hears it
            rng = random.Random(1)
            expected = {k: 0 for k in a.stats()}

            def garbage(k: int) -> list[tuple[bytes, str]]:
                """Forged samples around tick k, each with the counter it must land in."""
                good = encode(packet(2, k + 1))  # what the next real packet will look like
                out: list[tuple[bytes, str]] = []
                for n in (0, 1, 7, 139, 141, 500):
                    data = bytes(rng.getrandbits(8) for _ in range(n))
                    try:
                        decode(data)
                        reason = "accepted"  # never happens with this seed; checked below
                    except PacketError as e:
                        reason = "rejected_" + e.reason
                    out.append((data, reason))
                out += [(good[:n], "rejected_truncated") for n in (3, 4, 70, PACKET_SIZE - 1)]
                out.append((good + b"\0", "rejected_length"))
                out.append((b"XY" + good[2:], "rejected_bad_magic"))
                out.append((good[:2] + bytes([VERSION + 1]) + good[3:], "rejected_version"))
                out.append((good[:3] + bytes([0]) + good[4:], "rejected_vehicle_id"))
                wrong = packet(1, k + 1)  # claims to be vehicle 1 on vehicle 2's key
                out.append((encode(wrong), "wrong_sender"))
                nan = packet(2, k + 1)
                nan.xi_dot[2] = math.nan
                out.append((encode(nan), "rejected_non_finite"))
                out.append((encode(packet(2, k - 1)), "out_of_order"))  # replay of an old packet
                out.append((encode(packet(2, k)), "out_of_order"))  # duplicate of the last one
                return out

            for k in range(-1, 20):
                b.publish(packet(2, k))
                assert_same(a.receive(k), packet(2, k))
                expected["received"] += 1
                expected["accepted"] += 1
                for data, counter in garbage(k):
                    assert counter != "accepted"
                    forger.put(data)
                    expected["received"] += 1
                    expected[counter] += 1
                # samples from two sessions have no common order: wait until all forged ones are in
                assert wait_until(lambda: a.stats()["received"] == expected["received"]), a.stats()
                assert a.receive(k + 1, wait=False) is None  # no forged packet ever stands in for k+1
                assert_same(a.receive(k), packet(2, k))  # and the real k is still there
            s = a.stats()
            for name in expected:
                if name not in ("published", "republished"):
                    assert s[name] == expected[name], (name, s)
            assert s["timeouts"] == 0
            forger.undeclare()
            watch.undeclare()


def _start_vehicle_2(cfg: ZenohConfig) -> subprocess.Popen[str]:
    script = (
        "import json, sys, time\n"
        "from zenoh_link.peer_link import ZenohConfig, ZenohPeerLink\n"
        "from ground.peer_packet import PeerPacket\n"
        "link = ZenohPeerLink(2, ZenohConfig(**json.loads(sys.argv[1])))\n"
        "assert link.wait_for_peer(10.0)\n"
        "link.publish(PeerPacket(vehicle_id=2, seq=-1))\n"
        "print('ready', flush=True)\n"
        "time.sleep(60)\n"
    )
    return subprocess.Popen(
        [sys.executable, "-c", script, json.dumps(dataclasses.asdict(cfg))], stdout=subprocess.PIPE, text=True
    )


@pytest.mark.processes
def test_killed_peer_process_is_detected_within_100_ms() -> None:
    c1, c2 = configs(receive_timeout_s=5.0)
    lost = threading.Event()
    with ZenohPeerLink(1, c1, on_peer_lost=lost.set) as a:
        proc = _start_vehicle_2(c2)
        try:
            assert a.wait_for_peer(15.0)
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            got = a.receive(-1)
            assert got is not None and got.vehicle_id == 2 and got.seq == -1
            waiter_result: list[object] = []
            waiter = threading.Thread(target=lambda: waiter_result.append(a.receive(0)))  # blocked, up to 5 s
            waiter.start()
            time.sleep(0.05)
            t_kill = time.time()
            proc.kill()
            assert lost.wait(2.0)
            detection_s = a.peer_lost_wall_time - t_kill  # type: ignore[operator]
            waiter.join(1.0)
            assert not waiter.is_alive() and waiter_result == [None]  # woken by the loss, not the timeout
            t0 = time.monotonic()
            assert a.receive(1) is None  # the peer is known lost: no wait
            no_wait_s = time.monotonic() - t0
        finally:
            proc.kill()
            proc.wait(5.0)
            if proc.stdout is not None:
                proc.stdout.close()
        print(
            f"kill -> liveliness DELETE: {detection_s * 1e3:.2f} ms; receive on a lost peer: {no_wait_s * 1e6:.0f} us"
        )
        assert 0.0 <= detection_s < 0.1
        assert no_wait_s < 0.05
        s = a.stats()
        assert not a.peer_alive and s["peer_lost_events"] == 1 and s["timeouts"] == 0


def test_clean_close_gives_loss_and_a_restarted_peer_is_accepted_again() -> None:
    c1, c2 = configs(receive_timeout_s=5.0)
    lost: list[float] = []
    with ZenohPeerLink(1, c1, on_peer_lost=lambda: lost.append(time.time())) as a:
        b = ZenohPeerLink(2, c2)
        try:  # a failure before the close must not leave b's session open: it keeps pytest from exiting
            assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0) and a.peer_alive
            for k in range(-1, 6):
                b.publish(packet(2, k))
            assert_same(a.receive(5), packet(2, 5))
        finally:
            t_close = time.time()
            b.close()
        assert wait_until(lambda: not a.peer_alive, 2.0)
        print(f"close -> liveliness DELETE: {(a.peer_lost_wall_time - t_close) * 1e3:.2f} ms")  # type: ignore[operator]
        assert len(lost) == 1 and a.stats()["peer_lost_events"] == 1
        assert_same(a.receive(5), packet(2, 5))  # what did arrive is still served
        t0 = time.monotonic()
        assert a.receive(6) is None
        assert time.monotonic() - t0 < 0.05  # not the 5 s timeout
        # the restarted stack starts again at seq -1: accepted, not taken for a replay
        with ZenohPeerLink(2, c2) as b2:
            # b2 also waits: it re-puts its last packet on seeing a, which would be a duplicate here
            assert a.wait_for_peer(5.0) and b2.wait_for_peer(5.0) and a.peer_alive
            b2.publish(packet(2, -1))
            assert_same(a.receive(-1), packet(2, -1))
            assert a.receive(5, wait=False) is None  # the old session's packets are forgotten
            s = a.stats()
            assert s["peer_returns"] == 1 and s["out_of_order"] == 0


def test_timeout_returns_none_after_timeout_and_counts_it() -> None:
    with link_pair(receive_timeout_s=0.3) as (a, b):
        b.publish(packet(2, -1))
        assert_same(a.receive(-1), packet(2, -1))
        t0 = time.monotonic()
        assert a.receive(0) is None  # the peer is alive but never publishes tick 0
        dt = time.monotonic() - t0
        assert 0.29 <= dt < 0.6, dt
        assert a.stats()["timeouts"] == 1
        t0 = time.monotonic()
        assert a.receive(0, wait=False) is None  # the real-time caller does not wait
        assert a.receive(0, timeout_s=0.0) is None
        assert time.monotonic() - t0 < 0.05
        assert a.stats()["timeouts"] == 2  # wait=False is not a timeout; a zero timeout is
        # a later packet arrived, so an earlier missing one can never come: no wait for it
        b.publish(packet(2, 2))
        assert_same(a.receive(2), packet(2, 2))
        t0 = time.monotonic()
        assert a.receive(1) is None
        assert time.monotonic() - t0 < 0.05
        assert a.stats()["missed"] == 1


def test_packet_published_before_the_peer_exists_is_delivered() -> None:
    """Start-up order does not matter: the link re-puts its last packet when the peer appears."""
    c1, c2 = configs()
    with ZenohPeerLink(1, c1) as a:
        a.publish(packet(1, -1))  # nobody listens yet
        with ZenohPeerLink(2, c2) as b:
            assert_same(b.receive(-1, timeout_s=5.0), packet(1, -1))
            assert a.stats()["republished"] == 1


def test_client_mode_through_a_router() -> None:
    """mode='client' goes through a router (a zenoh session in router mode stands in for zenohd)."""
    port = free_port()
    router_cfg = zenoh.Config()
    router_cfg.insert_json5("mode", json.dumps("router"))
    router_cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router_cfg.insert_json5("scouting/multicast/enabled", "false")
    formation = f"t{uuid.uuid4().hex[:8]}"
    cfg = ZenohConfig(formation=formation, mode="client", connect=[f"tcp/127.0.0.1:{port}"])
    with zenoh.open(router_cfg):
        with ZenohPeerLink(1, cfg) as a, ZenohPeerLink(2, cfg) as b:
            assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
            for k in range(-1, 10):
                a.publish(packet(1, k))
                b.publish(packet(2, k))
                assert_same(b.receive(k), packet(1, k))
                assert_same(a.receive(k), packet(2, k))
            b.close()
            assert wait_until(lambda: not a.peer_alive, 2.0)


def test_lockstep_links_block_and_realtime_links_drop() -> None:
    """SITL's lockstep stacks must not lose a sample; ``ycable offboard`` must never block its loop on one."""
    from ground.runconfig import load_run_configs
    from zenoh_link.peer_link import zenoh_config

    cfgs = load_run_configs("scenario1")
    for vid in (1, 2):
        lockstep, realtime = zenoh_config(cfgs, vid, lockstep=True), zenoh_config(cfgs, vid, lockstep=False)
        assert lockstep.block_when_congested and not realtime.block_when_congested
        assert lockstep.listen == realtime.listen and lockstep.connect == realtime.connect
