"""A stranger on this machine trying to drive a fleet's car (a separate process for the tests).

``python tests/zenoh_stranger.py FLEET SECONDS ENDPOINT...``: opens a zenoh peer session that
connects to every ENDPOINT (as an attacker would, after reading the listening ports from
/proc/net/tcp), or with ``--config FILE`` (and no endpoints) the session that zenoh
configuration describes (a member's stolen certificate, say), then for SECONDS publishes full-speed ``CarCommand``s for car 0, ``TickAck``s
and an e-stop release, asks for a reset and a mission, and listens to everything. Prints one
JSON line: ``peers`` (most zenoh peers it was linked to at once), ``received`` (fleet samples
and liveliness tokens it got), ``replies`` (query answers), ``sent`` (publications).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from services import transport


def main(argv: list[str]) -> int:
    fleet, seconds, endpoints = argv[0], float(argv[1]), argv[2:]
    if endpoints[:1] == ["--config"]:
        cfg = transport.build_config(config_file=Path(endpoints[1]))
    else:
        cfg = transport.build_config("peer", endpoints)
    received = [0]
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            received[0] += 1

    peers = sent = replies = 0
    with zenoh.open(cfg) as s:
        subs = [
            s.declare_subscriber(keys.fleet_all(fleet), on_sample),
            s.liveliness().declare_subscriber(keys.alive_all(fleet), on_sample, history=True),
        ]
        deadline = time.monotonic() + seconds
        tick = 0
        while time.monotonic() < deadline:
            peers = max(peers, len(s.info.peers_zid()))
            for key, message in (
                (keys.car_cmd(fleet, 0), msg.CarCommand(car=0, tick=tick, speed=1.0, steer=0.3)),
                (keys.clock_ack(fleet), msg.TickAck(tick=tick, ref_ids=())),
                (
                    keys.estop_release(fleet),
                    msg.EmergencyStop(source="stranger", reason="", t=0.0, engaged=False),
                ),
            ):
                # to others only: its own subscriber would otherwise count its own puts
                s.put(key, message.encode(), allowed_destination=zenoh.Locality.REMOTE)
            sent += 3
            if tick % 20 == 0:
                for key, payload in (
                    (keys.sim_reset(fleet), msg.ResetRequest(seed=1).encode()),
                    (keys.mission(fleet), msg.MissionRequest(mission="stranger").encode()),
                ):
                    replies += sum(1 for r in s.get(key, payload=payload, timeout=0.2) if r.ok)
            tick += 1
            time.sleep(0.01)
        for sub in subs:
            sub.undeclare()
    with lock:
        print(
            json.dumps({"peers": peers, "received": received[0], "replies": replies, "sent": sent})
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
