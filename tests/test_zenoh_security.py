"""The inter-vehicle Zenoh link with mutual TLS and access control (issue 13; zenoh_link.security), real
sessions on loopback: the formation's two vehicles exchange their packets as over plain TCP; a session
without a certificate of the formation's CA cannot publish or subscribe; vehicle 2's certificate cannot
put a packet on vehicle 1's key or declare vehicle 1's liveliness token; client mode through a router
that enforces the same rules works."""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path

import pytest
import zenoh
from test_zenoh_peer import assert_same, free_port, free_port_pair, packet, wait_until

from zenoh_link.certs import make_formation_certs
from zenoh_link.peer_link import ZenohConfig, ZenohPeerLink, key_alive, key_state, peer_endpoints
from zenoh_link.security import router_config, session_settings, tls_settings

pytestmark = pytest.mark.network

SETTLE_S = 1.0  # for an attacker's session to connect and declare; its effect is then waited for, not slept


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("certs")
    make_formation_certs(folder)
    return folder


@pytest.fixture(scope="module")
def stranger(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Certificates of another CA: same names, not the formation's."""
    folder = tmp_path_factory.mktemp("stranger")
    make_formation_certs(folder)
    return folder


def raw_session(endpoints: list[str], tls: dict | None) -> zenoh.Session:
    """A third session connecting to ``endpoints`` (with ``tls``: mutual-TLS settings, else plain)."""
    extra = {} if tls is None else {"transport/link/tls": tls}
    return zenoh.open(ZenohConfig(formation="x", mode="peer", connect=endpoints, extra=extra).to_zenoh())


def secured_pair(certs: Path) -> tuple[ZenohConfig, ZenohConfig]:
    return peer_endpoints(free_port_pair(), formation=f"t{uuid.uuid4().hex[:8]}", tls_dir=certs)


def test_the_secured_pair_exchanges_packets_bit_exact(certs: Path) -> None:
    c1, c2 = secured_pair(certs)
    assert c1.listen[0].startswith("tls/") and c2.connect == c1.listen
    with ZenohPeerLink(1, c1) as a, ZenohPeerLink(2, c2) as b:
        assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
        for k in range(-1, 30):
            a.publish(packet(1, k))
            b.publish(packet(2, k))
            assert_same(b.receive(k), packet(1, k))
            assert_same(a.receive(k), packet(2, k))
        b.close()
        assert wait_until(lambda: not a.peer_alive, 2.0)  # liveliness works through the access control


@pytest.mark.parametrize("who", ["plain tcp", "tls without a certificate", "another CA's vehicle1"])
def test_a_session_without_the_formations_certificate_can_neither_publish_nor_subscribe(
    certs: Path, stranger: Path, who: str
) -> None:
    c1, c2 = secured_pair(certs)
    with ZenohPeerLink(1, c1) as a, ZenohPeerLink(2, c2) as b:
        assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
        endpoints = c1.listen + c2.listen
        if who == "plain tcp":
            tls, endpoints = None, [e.replace("tls/", "tcp/") for e in endpoints]
        elif who == "tls without a certificate":
            tls = {"root_ca_certificate": str(certs / "ca.pem"), "verify_name_on_connect": False}
        else:
            tls = tls_settings(stranger, "vehicle1")
        heard: list[bytes] = []
        with raw_session(endpoints, tls) as atk:
            atk.declare_subscriber(key_state(c1.formation, 1), lambda s: heard.append(bytes(s.payload.to_bytes())))
            time.sleep(SETTLE_S)
            for k in range(5):
                atk.put(key_state(c1.formation, 1), b"forged")
                a.publish(packet(1, k))
                assert_same(b.receive(k), packet(1, k))
            time.sleep(0.3)
        assert b.stats()["received"] == 5  # only vehicle 1's packets reached vehicle 2
        assert not [h for h in heard if h != b"forged"]  # and none of vehicle 1's reached the stranger (its own
        # puts come back to it locally)


def test_vehicle_2s_certificate_cannot_speak_for_vehicle_1(certs: Path) -> None:
    """A session holding vehicle 2's certificate (a copied key) puts packets on vehicle 1's key and declares
    vehicle 1's liveliness token at vehicle 2: both are denied, so when vehicle 1 goes, vehicle 2 sees it go."""
    c1, c2 = secured_pair(certs)
    a = ZenohPeerLink(1, c1)
    with ZenohPeerLink(2, c2) as b:
        assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
        with raw_session(c2.listen, tls_settings(certs, "vehicle2")) as atk:
            atk.liveliness().declare_token(key_alive(c1.formation, 1))
            time.sleep(SETTLE_S)
            for k in range(5):
                atk.put(key_state(c1.formation, 1), b"\x00" * 141)
                a.publish(packet(1, k))
                assert_same(b.receive(k), packet(1, k))
            time.sleep(0.3)
            assert b.stats()["received"] == 5
            a.close()
            assert wait_until(lambda: not b.peer_alive, 3.0), "the forged token kept vehicle 1 alive"


def test_client_mode_through_a_router_that_enforces_the_rules(certs: Path) -> None:
    port = free_port()
    formation = f"t{uuid.uuid4().hex[:8]}"
    ep = f"tls/127.0.0.1:{port}"
    rc = zenoh.Config()
    for key, value in router_config(certs, formation, [ep]).items():
        rc.insert_json5(key, json.dumps(value))
    extra = [session_settings(certs, f"vehicle{v}", formation, enforce=False) for v in (1, 2)]
    cfg = [ZenohConfig(formation=formation, mode="client", connect=[ep], extra=e) for e in extra]
    with zenoh.open(rc), ZenohPeerLink(1, cfg[0]) as a, ZenohPeerLink(2, cfg[1]) as b:
        assert a.wait_for_peer(5.0) and b.wait_for_peer(5.0)
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps("client"))
        c.insert_json5("connect/endpoints", json.dumps([ep]))
        c.insert_json5("transport/link/tls", json.dumps(tls_settings(certs, "vehicle2")))
        with zenoh.open(c) as atk:
            time.sleep(SETTLE_S)
            for k in range(-1, 10):
                atk.put(key_state(formation, 1), b"\x00" * 141)
                a.publish(packet(1, k))
                b.publish(packet(2, k))
                assert_same(b.receive(k), packet(1, k))
                assert_same(a.receive(k), packet(2, k))
            time.sleep(0.3)
        assert b.stats()["received"] == 11
