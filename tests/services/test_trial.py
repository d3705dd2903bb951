"""The launcher's side of a trial (services.trial) over real zenoh sessions on 127.0.0.1:
malformed samples are counted and dropped, well-formed ones recorded."""

from __future__ import annotations

from types import SimpleNamespace

import zenoh

from carpush_common.fleet import keys
from carpush_common.fleet import messages as msg
from carpush_common.fleet.membership import Members
from carpush_common.mission.trial import TrialRecord
from services.trial import TrialProtocol
from tests.support import wait_until


def test_malformed_samples_are_counted_and_good_ones_recorded(
    hub_and_peer: tuple[zenoh.Session, zenoh.Session],
) -> None:
    hub, peer = hub_and_peer
    # a fleet without a membership secret: the protocol verifies nothing (docs/safety.md)
    fleet = SimpleNamespace(session=hub, name="tp", n=1, secret=None, members=Members(1))
    protocol = TrialProtocol(fleet)  # type: ignore[arg-type]
    try:
        rec = TrialRecord(seed=0)
        protocol._record = rec  # as run() does while a trial is on
        good = msg.ObjectState(tick=1, t=0.05, pose=(0.1, 0.0, 0.0), twist=(0.0, 0.0, 0.0))

        def sent_and_heard() -> bool:
            # the launcher scores on the simulator's exact states (sim/truth)
            peer.put(keys.sim_truth_object("tp"), b"\xc1 not msgpack")
            peer.put(keys.sim_truth_car("tp", 0), msg.Ack(ok=True).encode())  # wrong type
            peer.put(keys.mission_status("tp"), b"")
            peer.put(keys.sim_truth_object("tp"), good.encode())
            return bool(rec.object_path) and protocol.drops.total >= 3

        wait_until(sent_and_heard, 10, "the samples", step=0.02)
        assert rec.object_path[0] == (0.05, 0.1, 0.0, 0.0)
        by_key = protocol.drops.by_key()
        assert by_key.get(keys.sim_truth_object("tp"), 0) > 0
        assert by_key.get(keys.sim_truth_car("tp", 0), 0) > 0
        assert by_key.get(keys.mission_status("tp"), 0) > 0
    finally:
        protocol.close()
