"""The launchers' port choice (``ycable.launcher.children.free_ports``): a port is only free if both TCP and
UDP can bind it (the runs use both: HIL and Zenoh over TCP, the ground-station and API links over UDP), it
lies outside the kernel's ephemeral range (so no port-0 bind can take it before our child binds it), and
a launch whose port was taken anyway is retried on fresh ports (``retry_on_port_clash``)."""

from __future__ import annotations

import socket

import pytest

from ycable.launcher.children import PORT_FLOOR, SitlError, ephemeral_range, free_ports, retry_on_port_clash

HOST = "127.0.0.1"


def _bound(kind: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, kind)
    s.bind((HOST, 0))
    return s


@pytest.mark.network
def test_a_port_bound_for_udp_only_is_not_free() -> None:
    """Before, only TCP was tried: a port some process held for UDP (a ground station, a PX4 link) was given
    to a run's UDP link, which then failed to bind."""
    with _bound(socket.SOCK_DGRAM) as udp, _bound(socket.SOCK_STREAM) as tcp:
        udp_only, tcp_only = udp.getsockname()[1], tcp.getsockname()[1]
        spare = free_ports(1)[0]
        assert free_ports(1, candidates=[udp_only, tcp_only, spare]) == [spare]


@pytest.mark.network
def test_free_ports_are_distinct_bindable_for_both_kinds_and_below_the_ephemeral_range() -> None:
    ports = free_ports(12)
    assert len(set(ports)) == 12
    lo = ephemeral_range()[0]
    assert all(PORT_FLOOR <= p < lo for p in ports)
    held = []
    try:
        for p in ports:
            for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
                s = socket.socket(socket.AF_INET, kind)
                held.append(s)
                s.bind((HOST, p))
    finally:
        for s in held:
            s.close()


@pytest.mark.network
def test_too_few_free_candidates_is_an_error_naming_the_count() -> None:
    with _bound(socket.SOCK_STREAM) as tcp, pytest.raises(SitlError, match="only 0 of 1 ports"):
        free_ports(1, candidates=[tcp.getsockname()[1]])


def test_a_launch_that_lost_a_port_is_retried_and_other_failures_are_not() -> None:
    calls: list[int] = []

    def clash_then_ok() -> str:
        calls.append(1)
        if len(calls) == 1:
            raise SitlError(
                "plant failed (exit code 1); its last stderr lines:\nOSError: [Errno 98] Address already in use"
            )
        return "flown"

    assert retry_on_port_clash(clash_then_ok) == "flown" and len(calls) == 2

    def broken() -> str:
        calls.append(1)
        raise SitlError("flightstack0 failed (exit code 2): bad config")

    calls.clear()
    with pytest.raises(SitlError, match="bad config"):
        retry_on_port_clash(broken)
    assert len(calls) == 1

    def always_taken() -> str:
        calls.append(1)
        raise SitlError("Address already in use (os error 98)")

    calls.clear()
    with pytest.raises(SitlError, match="in use"):
        retry_on_port_clash(always_taken, attempts=3)
    assert len(calls) == 3
