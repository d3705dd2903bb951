"""The launcher's side of a trial (services.trial) over real zenoh sessions on 127.0.0.1:
malformed samples are counted and dropped, well-formed ones recorded."""

from __future__ import annotations

import time
from types import SimpleNamespace

import zenoh

from carpush_common import keys
from carpush_common import messages as msg
from carpush_common.membership import Members
from services import transport
from services.trial import TrialProtocol, TrialRecord


def test_malformed_samples_are_counted_and_good_ones_recorded() -> None:
    endpoint = f"tcp/127.0.0.1:{transport.free_tcp_port()}"
    with (
        zenoh.open(transport.build_config(listen=[endpoint])) as hub,
        zenoh.open(transport.build_config(connect=[endpoint])) as peer,
    ):
        # a fleet without a membership secret: the protocol verifies nothing (docs/safety.md)
        fleet = SimpleNamespace(session=hub, name="tp", n=1, secret=None, members=Members(1))
        protocol = TrialProtocol(fleet)  # type: ignore[arg-type]
        try:
            rec = TrialRecord(seed=0)
            protocol._record = rec  # as run() does while a trial is on
            good = msg.ObjectState(tick=1, t=0.05, pose=(0.1, 0.0, 0.0), twist=(0.0, 0.0, 0.0))
            deadline = time.monotonic() + 10
            while not rec.object_path or protocol.drops.total < 3:
                assert time.monotonic() < deadline, "nothing arrived"
                # the launcher scores on the simulator's exact states (sim/truth)
                peer.put(keys.sim_truth_object("tp"), b"\xc1 not msgpack")
                peer.put(keys.sim_truth_car("tp", 0), msg.Ack(ok=True).encode())  # wrong type
                peer.put(keys.mission_status("tp"), b"")
                peer.put(keys.sim_truth_object("tp"), good.encode())
                time.sleep(0.02)
            assert rec.object_path[0] == (0.05, 0.1, 0.0, 0.0)
            by_key = protocol.drops.by_key()
            assert by_key.get(keys.sim_truth_object("tp"), 0) > 0
            assert by_key.get(keys.sim_truth_car("tp", 0), 0) > 0
            assert by_key.get(keys.mission_status("tp"), 0) > 0
        finally:
            protocol.close()
