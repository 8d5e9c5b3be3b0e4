"""The floor of the three-process lockstep (issue 14): the SITL's processes exchanging the SITL's bytes and
doing nothing else.

Usage: .venv/bin/python bench/sitl_floor.py [--steps 10000] [--no-zenoh] [--hil-transport tcp|unix]

Three processes, as `ycable sitl` runs them: a plant that, per 4 ms step, writes HIL_SENSOR + ODOMETRY
(+ HIL_STATE_QUATERNION and the payload truth every 5th step, the ground-truth rate) to each stack over
TCP and waits for each one's HIL_ACTUATOR_CONTROLS; two stacks that read those bytes, publish the peer
packet (its wire size) on Zenoh and wait for the peer's packet of the previous step, as the lockstep rule
says, then answer. The messages are real pymavlink frames encoded once; nothing is parsed, integrated or
computed. The real-time factor this reaches is what the SITL could reach with every part of a step but
the exchange made free; `bench/sitl_speed.py` gives the SITL's own. ``--hil-transport unix`` carries the
HIL bytes over Unix stream sockets instead of TCP (the SITL's optional local transport). The processes
are pinned as `ycable sitl` pins them (ycable.launcher.children.pin).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ycable.launcher.children import Child, free_ports, pin

STEP_S = 0.004
GT_EVERY = 5


def frames() -> tuple[bytes, bytes, bytes]:
    """(sensor bytes of a step, with the ground truth, actuator answer bytes): real frames, encoded once."""
    from pymavlink.dialects.v20 import common as mavlink

    from mavlink_bridge import hil

    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=0)
    z = np.zeros(3)
    sensors = hil.hil_sensor(4000, z, z).pack(mav) + hil.odometry(4000, z, z, z, z).pack(mav)
    truth = hil.hil_state_quaternion(4000, z, z, z, z, z).pack(mav)
    for name in ("L", "ALPHA", "BETA", "TENSION", hil.RELEASED_NAME):
        truth += hil.named_value(4, name, 0.0).pack(mav)
    stack = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    answer = mavlink.MAVLink_hil_actuator_controls_message(4000, [0.5] * 16, 128, 0).pack(stack)
    return sensors, sensors + truth, answer


def read_exact(sock: socket.socket, n: int, buf: bytearray) -> None:
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:n])
        if k == 0:
            raise ConnectionError("peer closed")
        got += k


def unix_path(port: int) -> str:
    """The Unix socket of a HIL port, in the abstract namespace as the SITL's (no file left behind)."""
    return f"\0ycable-floor-{port}"


def plant(hil_ports: list[int], steps: int, unix: bool) -> None:
    sensors, with_truth, answer = frames()
    listeners = []
    for port in hil_ports:
        if unix:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.bind(unix_path(port))
        else:
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
        s.listen(1)
        listeners.append(s)
    print("ready", flush=True)
    conns = [s.accept()[0] for s in listeners]
    for c in conns:
        if not unix:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = bytearray(len(answer))
    t0 = time.perf_counter()
    for k in range(steps):
        out = with_truth if k % GT_EVERY == 0 else sensors
        for c in reversed(conns):
            c.sendall(out)
        for c in conns:
            read_exact(c, len(answer), buf)
    wall = time.perf_counter() - t0
    print(f"{steps} steps in {wall:.3f} s: {1e6 * wall / steps:.1f} us per step, "
          f"real-time factor {steps * STEP_S / wall:.1f}x", flush=True)  # fmt: skip
    for c in conns:
        c.close()


def stack(hil_port: int, instance: int, steps: int, zenoh_ports: list[int], use_zenoh: bool, unix: bool) -> None:
    sensors, with_truth, answer = frames()
    pub = None
    got: dict[int, bytes] = {}
    cond = threading.Condition()
    if use_zenoh:
        import zenoh

        from zenoh_link.codec import PACKET_SIZE

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{zenoh_ports[instance]}"]')
        if instance == 1:
            conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{zenoh_ports[0]}"]')
        session = zenoh.open(conf)
        pub = session.declare_publisher(f"ycable/floor/{instance}", congestion_control=zenoh.CongestionControl.BLOCK)

        def on_sample(sample: zenoh.Sample) -> None:
            data = bytes(sample.payload.to_bytes())
            with cond:
                got[int.from_bytes(data[:4], "little")] = data
                cond.notify()

        session.declare_subscriber(f"ycable/floor/{1 - instance}", on_sample)
        packet = bytearray(PACKET_SIZE)
        time.sleep(1.0)  # the two sessions find each other
    if unix:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.connect(unix_path(hil_port))
    else:
        sock = socket.create_connection(("127.0.0.1", hil_port))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = bytearray(len(with_truth))
    for k in range(steps):
        read_exact(sock, len(with_truth) if k % GT_EVERY == 0 else len(sensors), buf)
        if pub is not None:
            packet[:4] = k.to_bytes(4, "little")
            pub.put(bytes(packet))
            if k > 0:
                with cond:
                    if not cond.wait_for(lambda k=k: (k - 1) in got, timeout=10.0):
                        raise TimeoutError(f"stack {instance}: no peer packet of step {k - 1}")
                    got.pop(k - 1)
        sock.sendall(answer)
    sock.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--no-zenoh", action="store_true", help="the HIL lockstep alone")
    ap.add_argument("--hil-transport", choices=("tcp", "unix"), default="tcp")
    ap.add_argument("--role", choices=("plant", "stack"), help=argparse.SUPPRESS)
    ap.add_argument("--instance", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--ports", default="", help=argparse.SUPPRESS)  # HIL0,HIL1,ZENOH0,ZENOH1
    args = ap.parse_args()
    if args.role is not None:
        ports = [int(p) for p in args.ports.split(",")]
        if args.role == "plant":
            plant(ports[:2], args.steps, args.hil_transport == "unix")
        else:
            unix = args.hil_transport == "unix"
            stack(ports[args.instance], args.instance, args.steps, ports[2:], not args.no_zenoh, unix)
        return
    ports = ",".join(map(str, free_ports(4)))
    me = [sys.executable, str(Path(__file__).resolve()), "--steps", str(args.steps), "--ports", ports]
    me += ["--no-zenoh"] if args.no_zenoh else []
    me += ["--hil-transport", args.hil_transport]
    p = subprocess.Popen([*me, "--role", "plant"], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    stacks = [subprocess.Popen([*me, "--role", "stack", "--instance", str(i)]) for i in (0, 1)]
    pin([Child("plant", p, Path()), *(Child(f"flightstack{i}", s, Path()) for i, s in enumerate(stacks))])
    hil = args.hil_transport.upper()
    print(f"the floor, {f'{hil} lockstep + Zenoh peer exchange' if not args.no_zenoh else f'{hil} lockstep alone'}:")
    print(p.stdout.read().strip())
    for s in stacks:
        s.wait(timeout=60)
    p.wait(timeout=60)


if __name__ == "__main__":
    main()
