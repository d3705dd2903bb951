"""One lockstep trial in one process, no zenoh: the simulator (carpush_common.sim, ``carpush
run``'s default trial noise for the seed), the coordinator's mission state machine
(carpush_common.mission.legs.Mission, CL-CBS repositioning included) and every car's controller as
the car service runs it (``carpush_common.control.car_agent.CarAgent`` around the MPPI controller, its
mission lease kept live), stepped in turn on the simulator's exact poses or, given a sensing model,
on what the fleet would measure (the sim service's pose sensor, each car's pose filter, the
coordinator's latency from the sensing). The benchmarks that set a fleet or a variant of the
mission against this loop share it.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carpush_common.config import CarActuation, SensingParams, load_scenario
from carpush_common.control.drive_adapt import DriveAdapter, DriveAdaptParams
from carpush_common.control.params import MppiParams
from carpush_common.geometry import Pose
from carpush_common.mission.estimation import EstimatorParams, FleetPoseFilter
from carpush_common.mission.legs import Mission
from carpush_common.mission.params import MissionParams, Observation
from carpush_common.mission.plan_legs import initial_car_poses
from carpush_common.planning.pipeline import make_plan
from carpush_common.planning.plan import Plan
from carpush_common.sim.params import SimParams, TrialNoise
from carpush_common.sim.sensing import PoseSensor

ROOT = Path(__file__).resolve().parents[1]

HOLD_AFTER = 0.5  # s, the car service's hold after a reference ends
LEARNED_DRIVE = DriveAdaptParams()  # the car service's default


@dataclass(frozen=True)
class InProcessTrial:
    """What one in-process trial did. Times in s; ``final_object_pose`` (x m, y m, theta rad) in
    the world frame; ``control_s`` has one entry per car; ``agents`` the cars' agents."""

    plan: Plan
    mission: Mission
    final_object_pose: tuple[float, float, float]
    sim_s: float
    wall_s: float
    ticks: int
    stepping_s: float
    planning_s: float
    control_s: np.ndarray
    agents: tuple[Any, ...] = ()  # the cars' CarAgents, as they ended


def run_trial(
    scenario_path: Path,
    seed: int,
    *,
    feedback: bool = False,
    mission_params: MissionParams | None = None,
    mppi: MppiParams | None = None,
    max_sim_s: float = 600.0,
    sim_overrides: dict[str, Any] | None = None,
    car_starts: np.ndarray | None = None,
    actuation: CarActuation | None = None,
    drive: DriveAdaptParams | None = LEARNED_DRIVE,
    planner_overrides: dict[str, Any] | None = None,
    object_delay: float = 0.0,
    object_stamped: bool = True,
    sensing: SensingParams | None = None,
) -> InProcessTrial:
    """Run mission ``trial-<seed>`` of the scenario until it finishes or ``max_sim_s`` of sim
    time has passed (then ``mission.finished`` is False). ``sim_overrides``: SimParams fields
    (a model mismatch such as ``speed_scale``); ``car_starts``: rear-axle start poses (N, 3)
    (e.g. ``carpush_common.planning.starts.scattered_car_starts``), by default at the first contacts;
    ``actuation`` replaces the scenario's ``[actuation]`` (real-car departures); ``drive``: the
    cars' learned drive (None: the model's, as ``carpush car --no-drive-adapt``);
    ``planner_overrides``: PlannerParams fields (e.g. ``turn_headroom``); ``object_delay``: the
    mission sees the object's pose that many s late (a sensor's latency nobody told it of:
    ``mission_params.object_latency`` stays as given), stamped with its sample time
    (``object_stamped``, as the fleet's ObjectState.pose_t) or not (then only the mission's
    assumed latency dates it); ``sensing``: the fleet's measurements (e.g.
    ``sensing_preset("mocap")``) instead of the exact poses: the sim service's sensor with the
    trial's seed, each car's pose filter over its own (learned) odometry and the others', and the
    mission told the sensor's latency, as the coordinator is (None: exact poses)."""
    from carpush_common.control import CarController
    from carpush_common.control.car_agent import CarAgent
    from carpush_common.mission.acceptance import make_repositioner
    from carpush_common.sim import Simulator
    from services.launcher import DEFAULT_NOISE

    scenario = load_scenario(scenario_path)
    if actuation is not None:
        scenario = dataclasses.replace(scenario, actuation=actuation)
    if planner_overrides:
        planner = dataclasses.replace(scenario.planner, **planner_overrides)
        scenario = dataclasses.replace(scenario, planner=planner)
    car_model = scenario.robots.car
    mppi = mppi or MppiParams()
    noise = TrialNoise(
        DEFAULT_NOISE.object_pose,
        DEFAULT_NOISE.car_pose,
        DEFAULT_NOISE.mu_ground,
        DEFAULT_NOISE.mu_contact,
    )
    plan = make_plan(scenario)
    sim = Simulator(scenario, SimParams(noise=noise, **(sim_overrides or {})))
    mission_id = f"trial-{seed}"
    cars = [
        CarAgent(
            i,
            lambda s: CarController(car_model, mppi, seed=s),
            mppi.dt,
            HOLD_AFTER,
            push_noise_scale=mppi.push_noise_scale,
            make_drive=None if drive is None else lambda: DriveAdapter(drive, car_model),
        )
        for i in range(scenario.robots.count)
    ]
    sensor = None if sensing is None else PoseSensor(sensing, len(cars) + 1, seed)
    filters: list[FleetPoseFilter] = []
    if sensor is not None and sensing is not None:
        sensor.reset(seed)
        estimator = EstimatorParams.for_sensing(sensing)
        filters = [FleetPoseFilter(estimator, car_model.wheelbase) for _ in cars]
        mission_params = dataclasses.replace(
            mission_params or MissionParams(), object_latency=estimator.latency
        )
    for car in cars:  # the coordinator's mission lease, live for the whole trial
        car.heartbeat(mission_id, 1, True, 0.0)
    wall0 = time.perf_counter()
    sim.reset(seed, initial_car_poses(plan, car_model) if car_starts is None else car_starts)
    mission = Mission(
        mission_id,
        scenario,
        plan,
        make_repositioner(scenario, 10.0),
        mission_params or MissionParams(),
        feedback=feedback,
    )
    tick = 0
    late: list[tuple[float, Pose]] = []  # (sim time, object pose) not yet seen
    stepping = planning = 0.0
    control = np.zeros(len(cars))
    while not mission.finished and sim.time <= max_sim_s:
        poses, speeds, steer = sim.car_poses(), sim.odometry(), sim.car_steering()
        pose_t: list[float | None] | None = None
        obj_t = sim.time
        if sensor is None:
            x, y, th = (float(v) for v in sim.object_pose())
        else:
            measured = sensor.observe(sim.time, np.vstack([poses, sim.object_pose()[None]]))
            stamps = np.clip(sensor.stamps(), 0.0, sim.time)
            poses = measured[: len(cars)]
            pose_t = [float(v) for v in stamps[: len(cars)]]
            x, y, th = (float(v) for v in measured[len(cars)])
            obj_t = float(stamps[len(cars)])
        late.append((obj_t, (x, y, th)))
        while len(late) > 1 and late[1][0] <= sim.time - object_delay + 1e-9:
            late.pop(0)
        seen_t, seen = late[0]
        obs = Observation(
            tick,
            sim.time,
            poses.copy(),
            speeds.copy(),
            seen,
            car_pose_t=pose_t,
            object_pose_t=(
                seen_t if (object_stamped and object_delay > 0.0) or sensor is not None else None
            ),
        )
        t0 = time.perf_counter()
        new_refs = mission.update(obs)
        planning += time.perf_counter() - t0
        for r in new_refs:  # the mission names each reference by its mission already
            cars[r.car].reference(r)
        if mission.finished:
            break
        cmds = np.zeros((len(cars), 2))
        for i, car in enumerate(cars):
            car.heartbeat(mission_id, 1, True, 0.0)
            t0 = time.perf_counter()
            own: Pose = (float(poses[i, 0]), float(poses[i, 1]), float(poses[i, 2]))
            if filters:
                odometry = {
                    j: (sim.time, tuple(poses[j]), float(speeds[j]), float(steer[j]))
                    for j in range(len(cars))
                }
                odometry[i] = (sim.time, tuple(poses[i]), *car.actual(speeds[i], steer[i]))
                estimates = filters[i].update(odometry)
                own = estimates[i]
                others = {j: estimates[j] for j in range(len(cars)) if j != i}
            else:
                others = {j: tuple(poses[j]) for j in range(len(cars)) if j != i}
            d = car.decide(
                own,
                float(speeds[i]),
                float(steer[i]),
                sim.time,
                others,
                mission_id,
                mission.ref_ids[i],
                measured=tuple(float(v) for v in poses[i]),
            )
            control[i] += time.perf_counter() - t0
            cmds[i] = (
                np.clip(d.speed, -car_model.max_speed, car_model.max_speed),
                np.clip(d.steer, -car_model.max_steer, car_model.max_steer),
            )
        t0 = time.perf_counter()
        sim.step(cmds)
        stepping += time.perf_counter() - t0
        tick += 1
    final = sim.object_pose()
    return InProcessTrial(
        plan=plan,
        mission=mission,
        final_object_pose=(float(final[0]), float(final[1]), float(final[2])),
        sim_s=sim.time,
        wall_s=time.perf_counter() - wall0,
        ticks=tick,
        stepping_s=stepping,
        planning_s=planning,
        control_s=control,
        agents=tuple(cars),
    )
