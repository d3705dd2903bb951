"""The simulated world: N cars and the object in MuJoCo, stepped at the control period.

Frames and units: world poses ``(x, y, theta)`` (m, m, rad); a car's pose is its rear-axle middle
and heading (``docs/architecture.md``); the object's pose is its centre. Commands per car are
``(speed m/s, steering rad)``: speed of the rear-axle middle along the heading, steering angle of
the kinematic bicycle (positive = left).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from carpush_common.config import CarModel, Scenario
from carpush_common.errors import SimulationError
from carpush_common.geometry import compose, relative, wrap_angle, wrap_angles
from carpush_common.kinematics import breakaway_many, clamp_commands, rate_limit
from carpush_common.planning.plan import Contact
from carpush_common.sim.mjcf import WorldNames, build_model
from carpush_common.sim.params import SimParams

FloatArray = NDArray[np.float64]

_RANGE_TOL = 1e-6  # beyond a limit by this much still counts as on it (float32 rounding)
_DRIVE_INT_LIMIT = 0.1  # m/s, anti-windup bound of the speed loop's integral term


def car_poses_for_contacts(
    contacts: Sequence[Contact], object_pose: Sequence[float], car: CarModel, gap: float = 0.0
) -> FloatArray:
    """Rear-axle world poses ``(N, 3)`` that put each car's bumper on its contact.

    Row ``i`` is the car of the contact with ``robot == i`` (robots must be 0..N-1). ``gap`` (m)
    leaves that much space between bumper and face (0: just touching).
    """
    by_robot = sorted(contacts, key=lambda c: c.robot)
    if [c.robot for c in by_robot] != list(range(len(by_robot))):
        raise SimulationError(
            f"contacts must name robots 0..{len(by_robot) - 1} once each, "
            f"got {[c.robot for c in contacts]}"
        )
    out = np.empty((len(by_robot), 3))
    for i, c in enumerate(by_robot):
        x, y, th = c.car_pose(object_pose, car)
        out[i] = (x - gap * math.cos(th), y - gap * math.sin(th), th)
    return out


def rear_face_contacts(scenario: Scenario, offsets: Sequence[float]) -> tuple[Contact, ...]:
    """Contacts of the pushing formation (paper Fig. 3-A): bumper middles on the object's rear face
    (body x = -size_x / 2) at lateral ``offsets`` (m, body y), pushing along body +x.

    Forces are zero: these describe placement only.
    """
    half_x = scenario.object.size[0] / 2
    return tuple(
        Contact(robot=i, point=(-half_x, float(y)), normal=(1.0, 0.0), f_normal=0.0, f_tangent=0.0)
        for i, y in enumerate(offsets)
    )


def physical_scenario(scenario: Scenario, params: SimParams) -> Scenario:
    """The scenario as the simulator builds it: the object's mass and frictions scaled by the
    model-mismatch factors of ``params`` (the scenario itself when they are all 1)."""
    if (params.object_mass_scale, params.mu_ground_scale, params.mu_contact_scale) == (1, 1, 1):
        return scenario
    obj = dataclasses.replace(
        scenario.object,
        mass=scenario.object.mass * params.object_mass_scale,
        mu_ground=scenario.object.mu_ground * params.mu_ground_scale,
    )
    robots = dataclasses.replace(
        scenario.robots, mu_contact=scenario.robots.mu_contact * params.mu_contact_scale
    )
    return dataclasses.replace(scenario, object=obj, robots=robots)


def _yaw_from_quat(q: FloatArray) -> FloatArray:
    """Yaw (rad, in [-pi, pi)) of quaternions ``(..., 4)`` in MuJoCo's (w, x, y, z) order."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return wrap_angles(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class Simulator:
    """MuJoCo simulation of a scenario's cars and object.

    Usage: ``sim = Simulator(scenario, SimParams()); sim.reset(seed, car_poses); sim.step(cmds)``.
    Each :meth:`step` holds one command per car for ``params.control_period`` seconds, applying
    the car's limits like the real drive (the actuation model of ``carpush_common.kinematics``):
    commands beyond ``max_speed`` or ``max_steer`` are errors; a nonzero |speed| below
    ``car.min_speed`` is raised to it (the VESC driver; no minimum when it is 0); the speed
    set-point slews at ``max_accel`` and the steering at ``max_steer_rate``; with
    ``latency_steps = k`` a command takes effect k steps after it was given; with
    ``params.speed_scale`` a car drives that fraction of the speed it is commanded (a car slower
    than modelled); the scenario's ``[actuation]`` (``CarActuation``, off by default) adds the
    real cars' departures: each car's speed gain (multiplied by ``speed_scale``) and steering
    offset, breakaway and holding speed, the throttle's own ramp rate. The wheeled drive
    is a velocity servo on the driven wheels' mean speed (``drive_kv``) with an integral term
    (``drive_ki``), like the VESC's speed loop; steering is per-wheel Ackermann. Runs are
    deterministic for a given seed (single-threaded MuJoCo).
    """

    def __init__(self, scenario: Scenario, params: SimParams | None = None) -> None:
        self.scenario = scenario
        self.params = params if params is not None else SimParams()
        self.car = scenario.robots.car
        self.n_cars = scenario.robots.count
        model, names = build_model(physical_scenario(scenario, self.params), self.params)
        self._model: mujoco.MjModel = model
        self._data: mujoco.MjData = mujoco.MjData(model)
        self._names: WorldNames = names
        m = model

        def body(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))

        def act(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name))

        def pair(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_PAIR, name))

        def geom(name: str) -> int:
            return int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name))

        self._car_body = np.array([body(b) for b in names.car_bodies])
        car_jnt = m.body_jntadr[self._car_body]
        self._car_qpos = m.jnt_qposadr[car_jnt].astype(int)
        self._car_qvel = m.jnt_dofadr[car_jnt].astype(int)
        self._obj_body = body(names.object_body)
        obj_jnt = m.body_jntadr[self._obj_body]  # slide x, y, z, hinge yaw
        self._obj_qpos = int(m.jnt_qposadr[obj_jnt])
        self._obj_qvel = int(m.jnt_dofadr[obj_jnt])
        self._planar = self.params.planar_cars
        if self._planar:
            self._act_planar = np.array([[act(a) for a in t] for t in names.planar_actuators])
        else:
            self._act_steer = np.array([[act(a) for a in t] for t in names.steer_actuators])
            self._act_drive = np.array([act(a) for a in names.drive_actuators])
        self._bumper_pair = np.array([pair(p) for p in names.bumper_pairs])
        self._support_pair = np.array([pair(p) for p in names.support_pairs])
        self._bumper_geom = np.array([geom(f"car{i}_bumper") for i in range(self.n_cars)])
        self._object_geom = geom("object_box")
        self._base_pair_friction = m.pair_friction.copy()

        scale = np.ones(self.n_cars)
        given = np.asarray(self.params.speed_scale[: self.n_cars], dtype=float)
        scale[: len(given)] = given
        drives = [scenario.actuation.for_car(i, float(scale[i])) for i in range(self.n_cars)]
        self._speed_scale = np.array([d.speed_gain for d in drives])  # (N,) actual / set-point
        self._steer_offset = np.array([d.steer_offset for d in drives])  # (N,) rad
        self._breakaway = np.array([d.breakaway_speed for d in drives])  # (N,) m/s
        self._holding = np.array([d.holding_speed for d in drives])  # (N,) m/s
        self._accel = np.array([d.max_accel or self.car.max_accel for d in drives])  # (N,) m/s^2
        self._moving = np.zeros(self.n_cars, dtype=bool)  # (N,) the wheels broke free
        self._speed_set = np.zeros(self.n_cars)
        self._steer_set = np.zeros(self.n_cars)
        self._drive_int = np.zeros(self.n_cars)  # m/s, integral correction of the speed loop
        self._pending: deque[FloatArray] = deque()
        self._t0 = 0.0
        self._is_reset = False

    # ----------------------------------------------------------------------------------------
    # setup

    @property
    def model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model (for rendering and inspection)."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The live MuJoCo data (for rendering and inspection; do not step it directly)."""
        return self._data

    @property
    def mu_ground(self) -> float:
        """Object-floor friction of the current trial (after noise)."""
        return float(self._model.pair_friction[self._support_pair[0], 0])

    @property
    def mu_contact(self) -> FloatArray:
        """Bumper-object friction per car ``(N,)`` of the current trial (after noise)."""
        return np.array(self._model.pair_friction[self._bumper_pair, 0])

    def reset(
        self,
        seed: int,
        car_poses: ArrayLike,
        object_pose: Sequence[float] | None = None,
    ) -> None:
        """Start a trial: cars at ``car_poses`` ``(N, 3)`` (rear-axle world poses), the object at
        ``object_pose`` (default: the scenario's start), all at rest, zero steering.

        ``seed`` draws the trial noise of ``params.noise`` (none by default). Contacts then
        settle for ``params.settle_time`` with zero commands; :attr:`time` restarts at 0.
        """
        poses = np.array(car_poses, dtype=float)
        if poses.shape != (self.n_cars, 3) or not np.all(np.isfinite(poses)):
            raise SimulationError(
                f"car_poses must be a finite ({self.n_cars}, 3) array of (x, y, theta), "
                f"got shape {poses.shape}"
            )
        obj = np.array(
            self.scenario.object.start if object_pose is None else object_pose, dtype=float
        )
        if obj.shape != (3,) or not np.all(np.isfinite(obj)):
            raise SimulationError(f"object_pose must be finite (x, y, theta), got {object_pose!r}")

        noise = self.params.noise
        rng = np.random.default_rng(seed)
        friction = self._base_pair_friction.copy()
        if noise.enabled:
            d_obj = rng.normal(0.0, 1.0, 3) * np.array(noise.object_pose_std)
            d_car = rng.normal(0.0, 1.0, (self.n_cars, 3)) * np.array(noise.car_pose_std)
            d_car[:, 0] = -np.abs(d_car[:, 0])
            g = 1.0 + rng.uniform(-noise.mu_ground_rel, noise.mu_ground_rel)
            c = 1.0 + rng.uniform(-noise.mu_contact_rel, noise.mu_contact_rel, self.n_cars)
            friction[self._support_pair, :2] *= g
            friction[self._bumper_pair, :2] *= c[:, None]
            # Move the whole team rigidly about the object's centre, then each car on its own.
            old_obj = (float(obj[0]), float(obj[1]), float(obj[2]))
            new_obj = compose(old_obj, d_obj.tolist())
            for i in range(self.n_cars):
                in_obj = relative(old_obj, poses[i].tolist())
                poses[i] = compose(compose(new_obj, in_obj), d_car[i].tolist())
            obj = np.array(new_obj)
        self._model.pair_friction[:] = friction

        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        self._place(poses, obj)
        d.xfrc_applied[:] = 0.0
        self._speed_set[:] = 0.0
        self._steer_set[:] = 0.0
        self._moving[:] = False
        self._drive_int[:] = 0.0
        self._pending = deque(np.zeros((self.n_cars, 2)) for _ in range(self.params.latency_steps))
        self._is_reset = True
        self._t0 = 0.0
        mujoco.mj_forward(m, d)
        for _ in range(round(self.params.settle_time / self.params.timestep)):
            self._substep(np.zeros(self.n_cars), np.zeros(self.n_cars))
        self._check_state()
        self._t0 = float(d.time)

    def show_state(self, car_poses: ArrayLike, object_pose: Sequence[float]) -> None:
        """Place the cars (rear-axle world poses ``(N, 3)``) and the object (x, y, theta) at rest,
        without stepping the physics: to show a recorded state. The next :meth:`step` needs a
        :meth:`reset` first."""
        poses = np.array(car_poses, dtype=float).reshape(-1, 3)
        obj = np.array(object_pose, dtype=float)
        if poses.shape != (self.n_cars, 3) or obj.shape != (3,):
            raise SimulationError(
                f"show_state needs ({self.n_cars}, 3) car poses and one object pose, got "
                f"{poses.shape} and {obj.shape}"
            )
        self._place(poses, obj)
        self._data.qvel[:] = 0.0
        self._is_reset = False
        mujoco.mj_forward(self._model, self._data)

    def _place(self, car_poses: FloatArray, object_pose: FloatArray) -> None:
        """Joint positions of the object and of every car's base for these world poses."""
        d = self._data
        x, y, th = object_pose
        d.qpos[self._obj_qpos : self._obj_qpos + 4] = (x, y, 0.0, th)
        r = self.car.wheel_radius
        for i in range(self.n_cars):
            a = self._car_qpos[i]
            cx, cy, cth = car_poses[i]
            if self._planar:
                d.qpos[a : a + 3] = (cx, cy, cth)
            else:
                d.qpos[a : a + 7] = (cx, cy, r, *_quat_yaw(cth))

    # ----------------------------------------------------------------------------------------
    # stepping

    def step(self, commands: ArrayLike) -> None:
        """Advance one control period with ``commands`` ``(N, 2)``: (speed m/s, steering rad).

        Raises :class:`SimulationError` for a wrong shape, a non-finite value, |speed| above
        ``max_speed`` or |steering| above ``max_steer``, or an unstable physics state.
        """
        if not self._is_reset:
            raise SimulationError("call reset() before step()")
        cmd = np.array(commands, dtype=float)
        if cmd.shape != (self.n_cars, 2):
            raise SimulationError(
                f"commands must have shape ({self.n_cars}, 2) (speed, steering), got {cmd.shape}"
            )
        if not np.all(np.isfinite(cmd)):
            bad = int(np.argwhere(~np.isfinite(cmd))[0, 0])
            raise SimulationError(f"car {bad}: command {cmd[bad].tolist()} is not finite")
        car = self.car
        for col, limit, what in ((0, car.max_speed, "speed"), (1, car.max_steer, "steering")):
            over = np.abs(cmd[:, col]) > limit + _RANGE_TOL
            if np.any(over):
                i = int(np.argmax(over))
                raise SimulationError(
                    f"car {i}: {what} command {cmd[i, col]:.6g} is beyond the limit +/-{limit:.6g}"
                )
        self._pending.append(clamp_commands(cmd, car))
        applied = self._pending.popleft()
        for _ in range(self.params.substeps):
            self._substep(applied[:, 0], applied[:, 1])
        self._check_state()

    def _substep(self, speed: FloatArray, steer: FloatArray) -> None:
        dt = self.params.timestep
        car = self.car
        self._speed_set = rate_limit(self._speed_set, speed, self._accel * dt)
        self._steer_set = rate_limit(self._steer_set, steer, car.max_steer_rate * dt)
        d = self._data
        v, self._moving = breakaway_many(
            self._speed_set * self._speed_scale, self._moving, self._breakaway, self._holding
        )
        delta = self._steer_set + self._steer_offset
        if self._planar:
            th = d.qpos[self._car_qpos + 2]
            d.ctrl[self._act_planar[:, 0]] = v * np.cos(th)
            d.ctrl[self._act_planar[:, 1]] = v * np.sin(th)
            d.ctrl[self._act_planar[:, 2]] = v * np.tan(delta) / car.wheelbase
        else:
            left, right, factor = _ackermann(delta, car.wheelbase, car.track)
            d.ctrl[self._act_steer[:, 0]] = left
            d.ctrl[self._act_steer[:, 1]] = right
            target = v * (factor if self.params.drive == "4wd" else 1.0)
            # Speed loop like the VESC's: a velocity servo (kv) plus an integral term, so the
            # wheels hold their speed under the pushing load instead of drooping by F / kv.
            wheel_speed = d.actuator_velocity[self._act_drive]
            ki = self.params.drive_ki
            self._drive_int += ki * dt * (target - wheel_speed)
            np.clip(self._drive_int, -_DRIVE_INT_LIMIT, _DRIVE_INT_LIMIT, out=self._drive_int)
            d.ctrl[self._act_drive] = target + self._drive_int
        mujoco.mj_step(self._model, d)

    def _check_state(self) -> None:
        d = self._data
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0 or not np.all(
            np.isfinite(d.qpos)
        ):
            raise SimulationError(
                f"physics became unstable at t = {self.time:.3f} s (non-finite acceleration); "
                "check for cars started inside the object or each other, or reduce timestep"
            )

    # ----------------------------------------------------------------------------------------
    # perturbations (tests, disturbance trials)

    def set_object_wrench(self, wrench: Sequence[float]) -> None:
        """Hold an external world-frame force and yaw moment ``(fx N, fy N, mz N m)`` on the
        object's centre until changed (zero to remove)."""
        w = np.asarray(wrench, dtype=float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise SimulationError(f"wrench must be finite (fx, fy, mz), got {wrench!r}")
        self._data.xfrc_applied[self._obj_body] = (w[0], w[1], 0.0, 0.0, 0.0, w[2])

    def set_object_twist(self, twist: Sequence[float]) -> None:
        """Set the object's body-frame velocity ``(vx m/s, vy m/s, omega rad/s)`` instantly."""
        tw = np.asarray(twist, dtype=float)
        if tw.shape != (3,) or not np.all(np.isfinite(tw)):
            raise SimulationError(f"twist must be finite (vx, vy, omega), got {twist!r}")
        th = self.object_pose()[2]
        c, s = math.cos(th), math.sin(th)
        a = self._obj_qvel
        self._data.qvel[a : a + 4] = (c * tw[0] - s * tw[1], s * tw[0] + c * tw[1], 0.0, tw[2])

    # ----------------------------------------------------------------------------------------
    # readers

    @property
    def time(self) -> float:
        """Seconds since the end of the last reset."""
        return float(self._data.time) - self._t0

    def car_poses(self) -> FloatArray:
        """Rear-axle world poses ``(N, 3)``: x m, y m, heading rad in [-pi, pi)."""
        q = self._data.qpos
        out = np.empty((self.n_cars, 3))
        for i, a in enumerate(self._car_qpos):
            if self._planar:
                out[i] = (q[a], q[a + 1], wrap_angle(float(q[a + 2])))
            else:
                out[i] = (q[a], q[a + 1], float(_yaw_from_quat(q[a + 3 : a + 7])))
        return out

    def car_speeds(self) -> FloatArray:
        """Forward speed (m/s) of each car's rear-axle middle ``(N,)``."""
        qv = self._data.qvel
        th = self.car_poses()[:, 2]
        vx = np.array([qv[a] for a in self._car_qvel])
        vy = np.array([qv[a + 1] for a in self._car_qvel])
        speeds: FloatArray = vx * np.cos(th) + vy * np.sin(th)
        return speeds

    def odometry(self) -> FloatArray:
        """What each car's VESC reports as its speed (m/s) ``(N,)``: the actual speed through the
        configured gain, so a car whose gain is off (``[actuation].speed_gain``,
        ``params.speed_scale``) reports its speed in command units, like a real MuSHR."""
        speeds: FloatArray = self.car_speeds() / self._speed_scale
        return speeds

    def car_steering(self) -> FloatArray:
        """Steering set-point (rad) of each car after rate limiting and latency ``(N,)``."""
        return self._steer_set.copy()

    def object_pose(self) -> FloatArray:
        """The object's world pose ``(3,)``: centre x m, y m, heading rad."""
        q = self._data.qpos
        a = self._obj_qpos
        return np.array([q[a], q[a + 1], wrap_angle(float(q[a + 3]))])

    def object_twist(self) -> FloatArray:
        """The object's body-frame velocity ``(3,)``: vx m/s, vy m/s, omega rad/s."""
        qv = self._data.qvel
        a = self._obj_qvel
        th = self.object_pose()[2]
        c, s = math.cos(th), math.sin(th)
        vx, vy = qv[a], qv[a + 1]
        return np.array([c * vx + s * vy, -s * vx + c * vy, qv[a + 3]])

    def bumper_wrenches(self) -> FloatArray:
        """What each car's bumper exerts on the object now ``(N, 3)``: force ``(fx, fy)`` (N) in
        the object's body frame and moment ``m`` (N m) about the object's centre, summed over
        the bumper's contacts (normal and friction)."""
        d = self._data
        out = np.zeros((self.n_cars, 3))
        f6 = np.zeros(6)
        centre = d.xpos[self._obj_body]
        th = self.object_pose()[2]
        c, s = math.cos(th), math.sin(th)
        for k in range(d.ncon):
            con = d.contact[k]
            if self._object_geom not in (con.geom1, con.geom2):
                continue
            other = con.geom1 if con.geom2 == self._object_geom else con.geom2
            hit = np.nonzero(self._bumper_geom == other)[0]
            if not hit.size:
                continue
            mujoco.mj_contactForce(self._model, d, k, f6)
            # contact frame rows: normal (geom1 -> geom2), two tangents; the force acts on geom2
            world = con.frame.reshape(3, 3).T @ f6[:3]
            if con.geom1 == self._object_geom:
                world = -world
            rx, ry = con.pos[0] - centre[0], con.pos[1] - centre[1]
            out[hit[0]] += (
                c * world[0] + s * world[1],
                -s * world[0] + c * world[1],
                rx * world[1] - ry * world[0],
            )
        return out

    def bumper_forces(self) -> FloatArray:
        """Total normal force (N) between each car's bumper and the object ``(N,)``."""
        d = self._data
        out = np.zeros(self.n_cars)
        f6 = np.zeros(6)
        for k in range(d.ncon):
            con = d.contact[k]
            if con.geom2 != self._object_geom and con.geom1 != self._object_geom:
                continue
            other = con.geom1 if con.geom2 == self._object_geom else con.geom2
            hit = np.nonzero(self._bumper_geom == other)[0]
            if hit.size:
                mujoco.mj_contactForce(self._model, d, k, f6)
                out[hit[0]] += f6[0]
        return out


def _quat_yaw(theta: float) -> tuple[float, float, float, float]:
    return (math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2))


def _ackermann(
    delta: FloatArray, wheelbase: float, track: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-wheel steering angles (left, right) for bicycle angles ``delta`` and, for 4WD, the
    ratio of the four wheels' mean ground speed to the rear-axle speed (open differentials)."""
    left = np.zeros_like(delta)
    right = np.zeros_like(delta)
    factor = np.ones_like(delta)
    turning = np.abs(delta) > 1e-9
    if np.any(turning):
        r = wheelbase / np.tan(delta[turning])  # signed rear-axle radius, + = left
        h = track / 2
        left[turning] = np.arctan(wheelbase / (r - h))
        right[turning] = np.arctan(wheelbase / (r + h))
        front = (np.hypot(r - h, wheelbase) + np.hypot(r + h, wheelbase)) / 2
        factor[turning] = (np.abs(r) + front) / (2 * np.abs(r))
    return left, right, factor
