"""The car controller's policy without a network (carpush_common/control/car_agent.py): the bounded
reference store, the idle/holding/tracking/stopped machine, the lease and the latch. A recording
fake stands beside the real MPPI controller (last test) to see what the agent asks of it."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from carpush_common.config import CarModel
from carpush_common.control.car_agent import CarAgent, ReferenceStore
from carpush_common.control.params import MppiParams
from carpush_common.control.reference import TimedReference
from carpush_common.errors import ControlError
from carpush_common.fleet.messages import Phase, SegmentReference


def ref(
    ref_id: int, mission: str = "m", t0: float = 0.0, car: int = 0, phase: Phase = "push"
) -> SegmentReference:
    times = t0 + np.linspace(0.0, 2.0, 41)
    poses = np.stack([0.3 * (times - t0), np.zeros(41), np.zeros(41)], axis=1)
    return SegmentReference(
        car=car,
        mission=mission,
        ref_id=ref_id,
        phase=phase,
        segment=0,
        times=times,
        poses=poses,
        speeds=np.full(41, 0.3),
        curvatures=np.zeros(41),
    )


class FakeController:
    """Records what it is given; commands (0.3, 0.01) or what ``out`` says."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.references: list[tuple[float, dict[int, Sequence[float]]]] = []
        self.noise_scales: list[float] = []
        self.calls = 0
        self.out = (0.3, 0.01)

    def set_reference(
        self,
        reference: TimedReference,
        formation: Mapping[int, Sequence[float]] | None = None,
        noise_scale: float = 1.0,
    ) -> None:
        self.references.append((float(reference.times[0]), dict(formation or {})))
        self.noise_scales.append(noise_scale)

    def command(
        self,
        state: Sequence[float],
        t: float,
        other_car_poses: Mapping[int, Sequence[float]] | None = None,
    ) -> tuple[float, float]:
        self.calls += 1
        return self.out


def agent(push_noise_scale: float = 1.0) -> tuple[CarAgent, list[FakeController]]:
    made: list[FakeController] = []

    def make(seed: int) -> FakeController:
        made.append(FakeController(seed))
        return made[-1]

    return CarAgent(0, make, dt=0.05, hold_after=0.5, push_noise_scale=push_noise_scale), made


def test_the_store_keeps_one_mission_and_the_highest_ids() -> None:
    s = ReferenceStore(capacity=4)
    assert s.add(ref(0), "") == "not_live"
    assert s.add(ref(0, "other"), "m") == "not_live"
    for i in range(6):
        assert s.add(ref(i), "m") == "stored"
    assert len(s) == 4 and s.get(5, "m") is not None and s.get(1, "m") is None
    latest = s.latest()
    assert latest is not None and latest.ref_id == 5
    assert s.add(ref(5), "m") == "known"
    # a sender whose ids go down cannot grow it (issue 8: 302 -> 775 MB in 5 s)
    down = ReferenceStore(capacity=4)
    verdicts = [down.add(ref(i), "m") for i in range(1000, -1, -1)]
    assert len(down) == 4 and verdicts.count("too_old") == 997
    assert sorted(down._refs) == [997, 998, 999, 1000]
    # another live mission replaces them all
    assert s.add(ref(0, "n"), "n") == "stored" and len(s) == 1 and s.get(5, "m") is None
    with pytest.raises(ControlError):
        ReferenceStore(0)


def test_no_lease_no_motion_and_references_of_other_missions_are_refused() -> None:
    a, made = agent()
    assert a.reference(ref(0)) == "not_live"
    d = a.decide((0, 0, 0), 0.0, 0.0, 0.0, {}, "m", 0)
    assert (d.speed, d.steer, d.state) == (0.0, 0.0, "idle") and not made
    assert a.heartbeat("m", 5, True, 0.0) == "started"
    assert a.reference(ref(0, "old")) == "not_live"
    assert a.reference(ref(0)) == "stored"
    d = a.decide((0, 0, 0), 0.0, 0.0, 0.5, {1: (0, -0.3, 0)}, "m", 0)
    assert (d.speed, d.state, d.ref_id) == (0.3, "tracking", 0)
    assert len(made) == 1 and made[0].references[0][0] == 0.0
    # lockstep: an ack of another mission, or no reference named: hold still
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.55, {}, "other", 0).speed == 0.0
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.6, {}, "m", -1).state == "idle"


def test_pushing_samples_with_the_push_noise_scale_other_phases_with_full_noise() -> None:
    a, made = agent(push_noise_scale=1 / 3)
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0, phase="position"))
    a.decide((0, 0, 0), 0.0, 0.0, 0.5, {})
    a.reference(ref(1, t0=0.6))
    a.decide((0, 0, 0), 0.0, 0.0, 0.7, {})
    assert made[0].noise_scales == [1.0, pytest.approx(1 / 3)]


def test_holding_before_and_after_the_reference_and_a_new_reference_is_set_once() -> None:
    a, made = agent()
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0, t0=1.0))
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.5, {}).state == "holding"  # starts at 1.0
    assert a.decide((0, 0, 0), 0.0, 0.0, 1.5, {}).state == "tracking"
    assert a.decide((0, 0, 0), 0.0, 0.0, 3.4, {}).state == "tracking"  # ended at 3 + 0.5
    assert a.decide((0, 0, 0), 0.0, 0.0, 3.6, {}).state == "holding"
    a.reference(ref(1, t0=3.6))
    a.decide((0, 0, 0), 0.0, 0.0, 3.7, {})
    a.decide((0, 0, 0), 0.0, 0.0, 3.75, {})
    assert [t for t, _ in made[0].references] == [1.0, 3.6]  # set once each, same controller
    # time going back (a reset) means a fresh controller
    a.decide((0, 0, 0), 0.0, 0.0, 0.1, {})
    assert len(made) == 2


def test_a_stale_pose_holds_and_a_long_hold_waits_for_the_shifted_reference() -> None:
    a, _ = agent()
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0, t0=0.0))
    assert a.decide((0, 0, 0), 0.3, 0.0, 0.5, {}).state == "tracking"
    d = a.decide((0, 0, 0), 0.3, 0.0, 0.55, {}, stale=("object",))
    assert (d.speed, d.state, a.stale) == (0.0, "holding", ("object",))
    # a short hold (under resume_hold 0.5 s): drives on with the same reference
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.8, {}).state == "tracking"
    # a long one: holds after the poses return, until a newer reference arrives
    for k in range(12):
        a.decide((0, 0, 0), 0.0, 0.0, 0.85 + 0.05 * k, {}, stale=("car 1",))
    assert a.decide((0, 0, 0), 0.0, 0.0, 1.5, {}).state == "holding"
    a.reference(ref(1, t0=0.6))
    assert a.decide((0, 0, 0), 0.0, 0.0, 1.55, {}).state == "tracking"
    # lockstep names the reference: the held one is still refused, the new one drives
    a.decide((0, 0, 0), 0.0, 0.0, 1.6, {}, "m", 1, stale=("object",))
    for k in range(12):
        a.decide((0, 0, 0), 0.0, 0.0, 1.65 + 0.05 * k, {}, "m", 1, stale=("object",))
    assert a.decide((0, 0, 0), 0.0, 0.0, 2.3, {}, "m", 1).state == "holding"
    a.reference(ref(2, t0=1.5))
    assert a.decide((0, 0, 0), 0.0, 0.0, 2.35, {}, "m", 2).state == "tracking"
    # a new mission's ids start again at 0: nothing is held over
    a.heartbeat("m2", 6, True, 3.0)
    a.reference(ref(0, mission="m2", t0=2.0))
    assert a.decide((0, 0, 0), 0.0, 0.0, 2.4, {}).state == "tracking"


def test_a_lapse_stops_the_car_drops_the_references_and_nothing_resumes() -> None:
    a, _ = agent()
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0))
    for k in range(1, 8):
        a.heartbeat("m", 5, True, 0.05 * k)
        assert a.check(0.05 * k + 0.01) is None
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.5, {}).speed == 0.3
    # silent from 0.35: lapsed after 0.25 s
    lapse = None
    t = 0.36
    while lapse is None and t < 1.0:
        lapse = a.check(t)
        t += 0.02
    assert lapse is not None and 0.6 < t <= 0.65
    assert len(a.refs) == 0
    d = a.decide((0, 0, 0), 0.0, 0.0, 0.6, {})
    assert (d.speed, d.state) == (0.0, "stopped")
    assert a.heartbeat("m", 5, True, 0.7) == "stale"
    assert a.reference(ref(1)) == "not_live"
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.8, {}).state == "stopped"
    # a new mission: the car answers again, with the new mission's references only
    assert a.heartbeat("n", 6, True, 1.0) == "started"
    assert a.decide((0, 0, 0), 0.0, 0.0, 1.0, {}).state == "idle"
    a.reference(ref(0, "n"))
    assert a.decide((0, 0, 0), 0.0, 0.0, 1.1, {}).state == "tracking"


def test_the_estop_latches_until_the_coordinators_release_for_a_new_lease() -> None:
    a, _ = agent()
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0))
    assert a.engage("operator", "stop", 0, 0.1) == "engaged"
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.5, {}).state == "stopped"
    assert a.release(6, 0.2)
    a.check(0.2)
    assert len(a.refs) == 0  # the release passed mission m: its references are gone
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.5, {}).state == "idle"


def test_the_mission_ending_drops_its_references() -> None:
    a, _ = agent()
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0))
    assert a.heartbeat("m", 5, False, 0.1) == "ended"
    assert len(a.refs) == 0
    assert a.decide((0, 0, 0), 0.0, 0.0, 0.5, {}).state == "idle"


def test_a_non_finite_command_is_a_control_error_and_a_fault_starts_afresh() -> None:
    a, made = agent()
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0))
    a.decide((0, 0, 0), 0.0, 0.0, 0.5, {})
    made[0].out = (math.nan, 0.0)
    with pytest.raises(ControlError, match="non-finite"):
        a.decide((0, 0, 0), 0.0, 0.0, 0.55, {})
    a.fault()
    a.decide((0, 0, 0), 0.0, 0.0, 0.6, {})
    assert len(made) == 2
    with pytest.raises(ControlError):
        a.reference(ref(0, car=1))


def test_with_the_real_mppi_controller() -> None:
    from carpush_common.control import CarController

    car = CarModel()
    params = MppiParams(num_samples=128, horizon=10)
    a = CarAgent(0, lambda seed: CarController(car, params, seed=seed), 0.05, 0.5)
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0))
    d = a.decide((0.0, 0.0, 0.0), 0.0, 0.0, 0.1, {})
    assert d.state == "tracking" and math.isfinite(d.speed) and 0.0 < d.speed <= car.max_speed


def test_with_a_learned_drive_the_controller_plans_in_actual_units() -> None:
    """Car 0 drives 80 % of its command and its odometry reports the command (a VESC whose gain
    is off): the agent learns the gain from the measured poses, hands the controller the actual
    speed and divides the controller's wanted speed by the gain; from rest it kicks."""
    from carpush_common.control.drive_adapt import DriveAdapter, DriveAdaptParams

    made: list[FakeController] = []
    states: list[Sequence[float]] = []

    def make(seed: int) -> FakeController:
        made.append(FakeController(seed))
        original = made[-1].command

        def command(state, t, others=None):
            states.append(tuple(state))
            return original(state, t, others)

        made[-1].command = command  # type: ignore[method-assign]
        return made[-1]

    car = CarModel()
    a = CarAgent(0, make, 0.05, 0.5, make_drive=lambda: DriveAdapter(DriveAdaptParams(), car))
    a.heartbeat("m", 5, True, 0.0)
    a.reference(ref(0, t0=0.0))
    d = a.decide((0, 0, 0), 0.0, 0.0, 0.0, {})
    assert d.speed == pytest.approx(0.4)  # at rest: the kick, 0.4 m/s actual at gain 1
    x = 0.0
    for k in range(1, 40):  # moving: 0.3 m/s of odometry, 0.24 m/s of poses
        x += 0.24 * 0.05
        d = a.decide((x, 0, 0), 0.3, 0.0, 0.05 * k, {}, measured=(x, 0.0, 0.0))
    assert a.drive is not None and a.drive.estimator.gain == pytest.approx(0.8, abs=0.01)
    assert states[-1][3] == pytest.approx(0.24, abs=0.005)  # the controller sees actual speed
    assert d.speed == pytest.approx(0.3 / 0.8, abs=0.01)  # it wanted 0.3 actual
    assert a.actual(0.3, 0.0)[0] == pytest.approx(0.24, abs=0.005)
