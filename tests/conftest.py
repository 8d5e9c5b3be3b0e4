"""Test tiers, enforced: a test that starts a process or opens a socket must say so with a marker.

* ``@pytest.mark.processes``: starts OS processes (SITL, the plant, offboard controllers, MAVProxy,
  the ``ycable`` script).
* ``@pytest.mark.network``: opens sockets or Zenoh sessions in the test process (a GCS link, a
  simulated vehicle, a Zenoh peer) on loopback.
* neither: the unit tier, ``make test-fast`` (pure logic, in memory).

An unmarked test that creates a socket or a subprocess fails at once with the marker it needs, so the
unit tier stays what it says. Zenoh's sessions open their sockets in Rust, out of this guard's sight;
every test that opens one uses ``zenoh_link`` and is marked ``network`` by its module.
"""

from __future__ import annotations

import socket
import subprocess

import pytest

_REAL_SOCKET = socket.socket
_REAL_POPEN_INIT = subprocess.Popen.__init__


def _refuse(marker: str, what: str):  # noqa: ANN202
    def refuse(*args: object, **kwargs: object) -> None:
        raise RuntimeError(f"this test {what}: mark it @pytest.mark.{marker} (see tests/conftest.py)")

    return refuse


@pytest.fixture(autouse=True)
def _tier_guard(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    marked = {m.name for m in request.node.iter_markers()}
    if "processes" not in marked:
        monkeypatch.setattr(subprocess.Popen, "__init__", _refuse("processes", "starts a process"))
    if not marked & {"processes", "network"}:
        monkeypatch.setattr(socket, "socket", _refuse("network", "opens a socket"))
