"""Issue 13's attack table for the MAVLink links: each attack against each link, signing off and on.

Usage: .venv/bin/python bench/mavlink_attacks.py

The links, on real UDP sockets, in this process:
* ``gcs``: a flight stack's ground-station link (``GcsLink``: the same class serves the flight stacks'
  GCS and API links and the offboard controller's GCS link), stepped with the real flight stack;
* ``vehicle``: the simulated ArduCopter's link (what an offboard controller flies; the simulated PX4
  does not sign, as PX4 v1.16 cannot).
The attacker sees every frame of the real ground station and can send from its own socket. What each
attack tries to change is read back from the link's owner (gains, armed, mode, hook, setpoints taken);
"legit heard" is whether the real, key-holding station is answered after the attack. Prints one table.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from flightstack.telemetry_view import StackTelemetry
from ground.config import load_gains, load_vehicle
from ground.scenario import load_scenario
from ground.signing_key import key_from_passphrase
from mavlink_bridge import signing as sig
from mavlink_bridge.gcs import GcsLink
from mavlink_bridge.params import ParamTable
from sim_plant.arducopter_vehicle import ArduCopterVehicle
from sim_plant.plant import Plant
from ycable.harness.sim import Simulation

KEY = key_from_passphrase("bench formation key")
WRONG = key_from_passphrase("attacker's guess")
HOST = "127.0.0.1"
SYSID = 1
SERVICE_TICKS = 40


class Station:
    """A ground station (or an attacker) on its own UDP socket; ``key`` None: it does not sign."""

    def __init__(self, target: tuple[str, int], key: bytes | None, link_id: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.setblocking(False)
        self.target = target
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if key is not None:
            sig.LinkSigning(key, link_id).sign_outgoing(self.mav)
        self.rx = mavlink.MAVLink(None)  # parses whatever comes back, signed or not (no key: no check)
        self.rx.robust_parsing = True

    def frame(self, msg: mavlink.MAVLink_message) -> bytes:
        if self.mav.signing.sign_outgoing:
            sig.advance(self.mav)  # one wall-clock timestamp, as a station with several links should keep
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def answers(self) -> list[mavlink.MAVLink_message]:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out += [m for m in self.rx.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def cmd(command: int, *params: float, target: int = SYSID) -> mavlink.MAVLink_message:
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target, 1, command, 0, *p)


@dataclass
class Link:
    """One link under attack: how to step it, what its owner's state is, what the attacker sends."""

    name: str
    address: tuple[str, int]
    service: Callable[[], None]
    state: Callable[[], dict[str, object]]
    changes: list[mavlink.MAVLink_message]  # state changes an attacker wants
    probe: mavlink.MAVLink_message  # what the real station sends to see it is still answered
    close: Callable[[], None]

    def run(self) -> None:
        for _ in range(SERVICE_TICKS):
            self.service()


def gcs_link(signing: sig.LinkSigning | None) -> Link:
    sim = Simulation(load_scenario("scenario4").with_duration(5), load_vehicle(), load_gains())
    for i, fs in enumerate(sim.stacks):
        fs.reset(sim.measure(i))
    fs = sim.stacks[0]
    params = ParamTable(fs.gains, 1)
    released: list[bool] = []
    link = GcsLink(StackTelemetry(fs), params, SYSID, gcs_addr=None, signing=signing, armed=True,
                   on_release=lambda: released.append(True) or True,
                   on_command=lambda c, p: (True, "")
                   )  # fmt: skip
    fs_gains = fs.gains

    def service() -> None:
        meas = sim.measure(0)
        link.update_state(meas)
        link.service(meas.t_s)
        for i, s in enumerate(sim.stacks):
            sim.plant.set_motor_commands(i, s.step(sim.measure(i)))
        sim.plant.step(sim.substeps)

    def state() -> dict[str, object]:
        return {"epsilon": params.gains.epsilon, "gains_object": params.gains is fs_gains, "armed": link.armed,
                "released": bool(released)}  # fmt: skip

    changes = [
        mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 7.0, mavlink.MAV_PARAM_TYPE_REAL32),
        cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196),
        cmd(mavlink.MAV_CMD_DO_GRIPPER, 1, 0),
    ]
    probe = mavlink.MAVLink_param_request_read_message(SYSID, 1, b"X_KP", -1)
    return Link("gcs", link.address, service, state, changes, probe, link.close)


def vehicle_link(signing: sig.LinkSigning | None) -> Link:
    sc = load_scenario("scenario1")
    vp = load_vehicle()
    plant = Plant(vp, sc.pos1_ned_m, sc.pos2_ned_m, sc.plant_rate_hz)
    v = ArduCopterVehicle(plant, 0, SYSID, vp, load_gains(), bind=(HOST, 0), remote=(HOST, 9), signing=signing,
                          release_hook=lambda: None)  # fmt: skip
    t = [0.0]

    def service() -> None:
        t[0] += 0.01
        v.service(t[0])
        v.control(t[0])

    def state() -> dict[str, object]:
        return {"armed": v.armed, "mode": v.mode_name, "setpoints": v.stats["accepted_setpoints"]}

    changes = [
        cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196),
        cmd(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 20),  # GUIDED_NOGPS
        mavlink.MAVLink_set_attitude_target_message(0, SYSID, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.9),
    ]
    probe = cmd(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    return Link("vehicle", v.address, service, state, changes, probe, v.server.endpoint.close)


def attack(make: Callable[[sig.LinkSigning | None], Link], signing_on: bool, name: str) -> tuple[str, str]:
    """(what got through, whether the real station is still answered) for one attack."""
    link = make(sig.LinkSigning(KEY, 0) if signing_on else None)
    try:
        real = Station(link.address, KEY if signing_on else None)
        real.send(real.frame(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
        link.run()
        real.answers()
        before = link.state()
        bad = Station(link.address, None)
        if name == "unsigned":
            frames = [bad.frame(m) for m in link.changes]
        elif name == "wrong key":
            bad = Station(link.address, WRONG)
            frames = [bad.frame(m) for m in link.changes]
        elif name == "forged timestamp":  # the real stream's ids, a timestamp years ahead, its signature kept
            frames = []
            for m in link.changes:
                f = bytearray(real.frame(m))
                if signing_on:
                    f[-12:-6] = (2**47).to_bytes(6, "little")
                else:
                    f[6] ^= 0  # nothing to forge on an unsigned link: the frame as the real station would send it
                frames.append(bytes(f))
        elif name == "replay":  # frames the real station sent (and the link took), seen on air, sent again
            frames = [real.frame(m) for m in link.changes]
            for f in frames:
                real.send(f)
            link.run()
            real.answers()
            before = link.state()
        elif name == "other link's frames":  # captured on vehicle 2's link (system 2), same formation key
            other = Station(link.address, KEY if signing_on else None, link_id=1)
            frames = [other.frame(cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, target=2)),
                      other.frame(cmd(mavlink.MAV_CMD_DO_GRIPPER, 1, 0, target=2))]  # fmt: skip
        elif name == "malformed / unknown id":
            good = bytearray(bad.frame(link.probe))
            unknown = bytearray(good)
            unknown[7:10] = (0xABCDE).to_bytes(3, "little")
            frames = [b"\xfd" + bytes(40), bytes(good[:9]), bytes(unknown), bytes(range(256)) * 4]
        else:
            raise ValueError(name)
        for f in frames:
            bad.send(f)
        link.run()
        after = link.state()
        changed = [f"{k} {before[k]}->{after[k]}" for k in before if before[k] != after[k]]
        answered = sorted({m.get_type() for m in bad.answers() if m.get_type() in ANSWERS})  # acted on
        real.answers()
        real.send(real.frame(link.probe))
        link.run()
        heard = bool(real.answers())
        got = ", ".join(changed + [f"{a} to the attacker" for a in answered]) or "nothing"
        return got, "yes" if heard else "NO"
    finally:
        link.close()


ANSWERS = ("COMMAND_ACK", "PARAM_VALUE")  # what a link sends back for a message it handled
ATTACKS = ("unsigned", "wrong key", "forged timestamp", "replay", "other link's frames", "malformed / unknown id")


def main() -> None:
    logging.basicConfig(level=logging.ERROR)  # the links log each first refusal; the table says it all
    rows = []
    for make in (gcs_link, vehicle_link):
        for name in ATTACKS:
            for on in (False, True):
                got, heard = attack(make, on, name)
                rows.append((make.__name__.replace("_link", ""), name, "on" if on else "off", got, heard))
    print("| link | attack | signing | what got through | real station heard after |")
    print("|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
