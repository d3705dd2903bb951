"""The coordinator's request intake (carpush_common.fleet.intake): per-sender token buckets, bounded
queues, round-robin service, bounded senders; pure, time passed in."""

from __future__ import annotations

import pytest

from carpush_common.errors import ScenarioError
from carpush_common.fleet.intake import Intake, IntakeParams, TokenBucket


def test_a_bucket_spends_its_burst_then_refills_at_its_rate() -> None:
    b = TokenBucket(rate=2.0, burst=3, now=0.0)
    assert [b.take(0.0) for _ in range(4)] == [True, True, True, False]
    assert not b.take(0.4)  # 0.8 of a token
    assert b.take(0.5)
    assert not b.take(0.5)
    assert [b.take(100.0) for _ in range(4)] == [True, True, True, False]  # never above burst


def test_a_flood_from_one_sender_is_refused_with_the_true_reason_and_keeps_nothing() -> None:
    intake: Intake[int] = Intake(IntakeParams(rate=1.0, burst=3, queue=2))
    verdicts = [intake.offer("stranger#1", i, 0.0) for i in range(10_000)]
    assert [v.ok for v in verdicts[:2]] == [True, True]
    assert all(not v.ok for v in verdicts[2:])
    assert "already waiting" in verdicts[2].reason
    assert len(intake) == 2 and intake.refused == 9_998
    intake.drain()
    # nothing waiting: the bucket (3 at once) is what refuses now, and says so
    later = [intake.offer("stranger#1", i, 0.0) for i in range(3)]
    assert [v.ok for v in later] == [True, False, False]
    assert "rate limited" in later[1].reason and "stranger#1" in later[1].reason


def test_the_operator_is_served_after_at_most_one_request_of_a_flooding_sender() -> None:
    intake: Intake[str] = Intake(IntakeParams(rate=1000.0, burst=1000, queue=1000))
    for i in range(500):
        assert intake.offer("flood#a", f"f{i}", 0.0).ok
    assert intake.offer("operator#b", "mine", 0.0).ok
    served = [intake.take() for _ in range(3)]
    assert served == [("flood#a", "f0"), ("operator#b", "mine"), ("flood#a", "f1")]


def test_senders_are_bounded_and_the_least_recent_idle_one_is_forgotten() -> None:
    intake: Intake[int] = Intake(IntakeParams(rate=1.0, burst=1, queue=1, max_senders=4))
    for i in range(4):
        assert intake.offer(f"s{i}", i, 0.0).ok
    # every remembered sender has a request waiting: a fifth is refused, nothing grows
    refused = intake.offer("s4", 4, 0.0)
    assert not refused.ok and "too many senders" in refused.reason
    assert intake.senders == 4
    assert intake.take() == ("s0", 0)
    # s0 is idle now: forgotten for the new sender (its spent bucket with it)
    assert intake.offer("s4", 4, 0.0).ok
    assert intake.senders == 4
    for i in range(100_000):
        intake.offer(f"x{i}", i, 0.0)
    assert intake.senders == 4 and len(intake) == 4


def test_intake_params_are_checked() -> None:
    with pytest.raises(ScenarioError, match="rate"):
        IntakeParams(rate=0.0)
    with pytest.raises(ScenarioError, match="queue"):
        IntakeParams(queue=0)
