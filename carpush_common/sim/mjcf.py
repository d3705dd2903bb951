"""MJCF (MuJoCo XML) for a scenario: wheeled MuSHR-like cars, the object, the floor, obstacles.

Frames: world z up, poses in the floor plane. Each car's root body ``car{i}`` has its origin at the
middle of the rear axle (at wheel-centre height) with x forward, the frame of
:class:`~carpush_common.config.CarModel`. The object's body ``object`` has its origin at the box
centre.

Friction is set per pair with explicit ``<contact><pair>`` elements, so nothing depends on
MuJoCo's "larger of the two geoms" rule:

- object support spheres - floor: ``mu_ground``;
- bumper - object: ``mu_contact``;
- wheels - floor: ``SimParams.mu_wheel``, with a stiffer contact (time constant 0.01 s, twice
  the default time step) so the wheels roll without the creep that let the car run up to 0.03 m/s
  ahead of its wheels while accelerating.

All other geoms that may touch (chassis, object box, obstacles, walls) collide through the
contype/conaffinity bit 2 with the default friction; the floor, the wheels, the bumpers and the
support spheres collide only through the explicit pairs.

The object rests on a grid of small spheres rather than on its box, because a box on a plane
touches at its four bottom corners: that support resists rotation about twice as much as the
uniform pressure the planner assumes (``../shared/reference/mechanics.md``). Each sphere sits on
its own light "foot" body, a vertical slide joint with a stiff, heavily damped spring (static
deflection 2 mm). The springs fix each sphere's share of the weight. Without them, MuJoCo's
constraint solver shifts the normal load of parallel contacts on one rigid body towards the
fastest-sliding ones (measured: all load on the four outermost spheres when the object spins,
1.85 m_max instead of m_max), because the solver is free to split the load between redundant
contacts. The object's joints are slide x, y, z and a yaw hinge: it cannot pitch or roll (the
real box, pushed at about 0.06 m height with mu_ground * 0.06 < half its depth, does not tip).

The Jacobian is forced sparse: with "auto", models under 60 degrees of freedom (the planar cars)
get the dense one, which measured 5x slower here.

The support friction rows use a weak reference damping (``solreffriction = (-0.01, -10)``, i.e.
10 1/s instead of about 100 1/s from the default solref). With the default, sliding makes
MuJoCo's soft elliptic cone push the contacts apart (the normal reference grows with
mu * damping * slip speed): the spheres hop, the friction force chatters by about +/-5 m/s^2 on
the object, the bumpers lose contact for 2 of every 7 steps and slide along the face (measured:
about 5 mm/s of lateral slip at a tangential load of a tenth of the friction limit). The weak
damping makes sliding smooth; the price is a slower stop from low speeds (a box released at
0.3 m/s slides about 2.7 cm instead of 1.1 cm) and a slow creep below the friction limit (about
3 mm/s at 0.9 f_max).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import mujoco

from carpush_common.config import GRAVITY, CarModel, Scenario
from carpush_common.sim.params import SimParams

# Car body layout in the rear-axle frame (m); heights relative to the wheel centres.
_CHASSIS_Z = (-0.01, 0.09)
_BUMPER_Z = (-0.024, 0.046)
_WHEEL_MASS = 0.2  # kg each
_KNUCKLE_MASS = 0.05  # kg each
_BUMPER_MASS = 0.1  # kg
_STEER_KP = 20.0  # N m/rad, steering servo stiffness
_STEER_KV = 0.5  # N m s/rad, steering servo damping
_STEER_ARMATURE = 0.01  # kg m^2, reflected servo inertia
_WHEEL_ARMATURE = 1e-4  # kg m^2
_SUPPORT_RADIUS = 0.005  # m
_FOOT_MASS_FRACTION = 0.4  # share of the object's mass carried by the support feet
_FOOT_DEFLECTION = 0.002  # m, static compression of each foot spring
_FOOT_DAMPING_RATIO = 10.0  # foot spring damping, relative to critical for its load
_SUPPORT_FRICTION_DAMPING = 10.0  # 1/s, reference damping of the support friction rows
_OBSTACLE_HEIGHT = 0.3  # m
_WALL_THICKNESS = 0.05  # m
_WALL_HEIGHT = 0.2  # m
_COLLIDE = 'contype="2" conaffinity="2"'
_NO_COLLIDE = 'contype="0" conaffinity="0"'
_WHEELS = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True)
class WorldNames:
    """Names of the model elements the simulator reads and writes (all index by car)."""

    car_bodies: tuple[str, ...]
    steer_actuators: tuple[tuple[str, str], ...]  # (left, right) per car, wheeled model
    drive_actuators: tuple[str, ...]  # one per car (wheeled: tendon velocity servo)
    planar_actuators: tuple[tuple[str, str, str], ...]  # (vx, vy, yaw rate) per car, planar model
    bumper_pairs: tuple[str, ...]  # one per car
    support_pairs: tuple[str, ...]
    object_body: str = "object"


def support_grid(size_x: float, size_y: float, params: SimParams) -> list[tuple[float, float]]:
    """Centres (m, object frame) of the support spheres: a cell-centred grid over the footprint.

    The count per axis is ``ceil(size / support_spacing)``, clipped to [2, support_max_per_axis].
    """
    counts = []
    for s in (size_x, size_y):
        n = math.ceil(s / params.support_spacing - 1e-9)
        counts.append(min(max(n, 2), params.support_max_per_axis))
    nx, ny = counts
    return [
        ((i + 0.5) * size_x / nx - size_x / 2, (j + 0.5) * size_y / ny - size_y / 2)
        for i in range(nx)
        for j in range(ny)
    ]


def _f(v: float) -> str:
    return f"{v:.6g}"


def _vec(*vs: float) -> str:
    return " ".join(_f(v) for v in vs)


def _friction(mu: float) -> str:
    return _vec(mu, mu, 0.005, 0.0001, 0.0001)


def _wheeled_car(i: int, car: CarModel, params: SimParams) -> tuple[str, list[str], list[str]]:
    """Body, actuators and tendon XML for wheeled car ``i`` (placed at the origin)."""
    r = car.wheel_radius
    half_t = car.track / 2
    chassis_len = car.chassis_front + car.chassis_rear
    chassis_cx = (car.chassis_front - car.chassis_rear) / 2
    chassis_mass = car.mass - 4 * _WHEEL_MASS - 2 * _KNUCKLE_MASS - _BUMPER_MASS
    if chassis_mass <= 0.1:
        chassis_mass = 0.1
    cz = (_CHASSIS_Z[0] + _CHASSIS_Z[1]) / 2
    bz = (_BUMPER_Z[0] + _BUMPER_Z[1]) / 2
    p = f"car{i}"

    def wheel(tag: str) -> str:
        return (
            f'<geom name="{p}_wheel_{tag}" type="sphere" size="{_f(r)}" mass="{_f(_WHEEL_MASS)}" '
            f'{_NO_COLLIDE} group="3"/>'
            f'<geom type="cylinder" size="{_vec(r, 0.0205)}" zaxis="0 1 0" mass="0" '
            f'{_NO_COLLIDE} rgba="0.1 0.1 0.1 1"/>'
        )

    steer_range = f"{_vec(-1.0, 1.0)}"
    body = f"""
    <body name="{p}" pos="0 0 {_f(r)}">
      <freejoint name="{p}_root"/>
      <geom name="{p}_chassis" type="box" pos="{_vec(chassis_cx, 0, cz)}"
            size="{_vec(chassis_len / 2, car.chassis_width / 2, (_CHASSIS_Z[1] - _CHASSIS_Z[0]) / 2)}"
            mass="{_f(chassis_mass)}" {_COLLIDE} rgba="0.2 0.35 0.8 1"/>
      <geom name="{p}_bumper" type="box"
            pos="{_vec(car.bumper_front - car.bumper_depth / 2, 0, bz)}"
            size="{_vec(car.bumper_depth / 2, car.bumper_width / 2, (_BUMPER_Z[1] - _BUMPER_Z[0]) / 2)}"
            mass="{_f(_BUMPER_MASS)}" {_NO_COLLIDE} rgba="0.9 0.5 0.1 1"/>
      <site name="{p}_axle" pos="0 0 0" size="0.01"/>
      <body name="{p}_rl" pos="{_vec(0, half_t, 0)}">
        <joint name="{p}_spin_rl" type="hinge" axis="0 1 0" armature="{_f(_WHEEL_ARMATURE)}"/>
        {wheel("rl")}
      </body>
      <body name="{p}_rr" pos="{_vec(0, -half_t, 0)}">
        <joint name="{p}_spin_rr" type="hinge" axis="0 1 0" armature="{_f(_WHEEL_ARMATURE)}"/>
        {wheel("rr")}
      </body>
      <body name="{p}_knuckle_l" pos="{_vec(car.wheelbase, half_t, 0)}">
        <joint name="{p}_steer_l" type="hinge" axis="0 0 1" range="{steer_range}" limited="true"
               armature="{_f(_STEER_ARMATURE)}"/>
        <inertial pos="0 0 0" mass="{_f(_KNUCKLE_MASS)}" diaginertia="1e-5 1e-5 1e-5"/>
        <body name="{p}_fl">
          <joint name="{p}_spin_fl" type="hinge" axis="0 1 0" armature="{_f(_WHEEL_ARMATURE)}"/>
          {wheel("fl")}
        </body>
      </body>
      <body name="{p}_knuckle_r" pos="{_vec(car.wheelbase, -half_t, 0)}">
        <joint name="{p}_steer_r" type="hinge" axis="0 0 1" range="{steer_range}" limited="true"
               armature="{_f(_STEER_ARMATURE)}"/>
        <inertial pos="0 0 0" mass="{_f(_KNUCKLE_MASS)}" diaginertia="1e-5 1e-5 1e-5"/>
        <body name="{p}_fr">
          <joint name="{p}_spin_fr" type="hinge" axis="0 1 0" armature="{_f(_WHEEL_ARMATURE)}"/>
          {wheel("fr")}
        </body>
      </body>
    </body>"""
    driven = _WHEELS if params.drive == "4wd" else ("rl", "rr")
    coef = 1.0 / len(driven)
    tendon = (
        f'<fixed name="{p}_drive">'
        + "".join(f'<joint joint="{p}_spin_{w}" coef="{_f(coef)}"/>' for w in driven)
        + "</fixed>"
    )
    fl = params.drive_force_limit
    actuators = [
        f'<position name="{p}_steer_l" joint="{p}_steer_l" kp="{_f(_STEER_KP)}" '
        f'kv="{_f(_STEER_KV)}" ctrlrange="{steer_range}" ctrllimited="true"/>',
        f'<position name="{p}_steer_r" joint="{p}_steer_r" kp="{_f(_STEER_KP)}" '
        f'kv="{_f(_STEER_KV)}" ctrlrange="{steer_range}" ctrllimited="true"/>',
        f'<velocity name="{p}_drive" tendon="{p}_drive" kv="{_f(params.drive_kv)}" '
        f'gear="{_f(r)}" forcerange="{_vec(-fl, fl)}" forcelimited="true"/>',
    ]
    return body, actuators, [tendon]


def _planar_car(i: int, car: CarModel, params: SimParams) -> tuple[str, list[str], list[str]]:
    """Planar car ``i``: slide x, slide y and yaw hinge, each driven by a velocity actuator.

    The simulator sets the actuators to the kinematic bicycle's world velocity every physics step.
    Rigid in velocity: in a multi-car formation nothing complies, so bumpers creep along the face.
    """
    del params
    p = f"car{i}"
    chassis_len = car.chassis_front + car.chassis_rear
    chassis_cx = (car.chassis_front - car.chassis_rear) / 2
    cz = (_CHASSIS_Z[0] + _CHASSIS_Z[1]) / 2
    bz = (_BUMPER_Z[0] + _BUMPER_Z[1]) / 2
    r = car.wheel_radius
    body = f"""
    <body name="{p}" pos="0 0 {_f(r)}">
      <joint name="{p}_x" type="slide" axis="1 0 0"/>
      <joint name="{p}_y" type="slide" axis="0 1 0"/>
      <joint name="{p}_yaw" type="hinge" axis="0 0 1"/>
      <geom name="{p}_chassis" type="box" pos="{_vec(chassis_cx, 0, cz)}"
            size="{_vec(chassis_len / 2, car.chassis_width / 2, (_CHASSIS_Z[1] - _CHASSIS_Z[0]) / 2)}"
            mass="{_f(car.mass - _BUMPER_MASS)}" {_COLLIDE} rgba="0.2 0.35 0.8 1"/>
      <geom name="{p}_bumper" type="box"
            pos="{_vec(car.bumper_front - car.bumper_depth / 2, 0, bz)}"
            size="{_vec(car.bumper_depth / 2, car.bumper_width / 2, (_BUMPER_Z[1] - _BUMPER_Z[0]) / 2)}"
            mass="{_f(_BUMPER_MASS)}" {_NO_COLLIDE} rgba="0.9 0.5 0.1 1"/>
      <site name="{p}_axle" pos="0 0 0" size="0.01"/>
    </body>"""
    # Stiff enough that a 4 N push barely slows the car (4 N / kv = 0.4 mm/s).
    kv = 1e4
    actuators = [
        f'<velocity name="{p}_vx" joint="{p}_x" kv="{_f(kv)}"/>',
        f'<velocity name="{p}_vy" joint="{p}_y" kv="{_f(kv)}"/>',
        f'<velocity name="{p}_wz" joint="{p}_yaw" kv="{_f(kv * 0.05)}"/>',
    ]
    return body, actuators, []


def build_mjcf(scenario: Scenario, params: SimParams) -> tuple[str, WorldNames]:
    """The MJCF document for ``scenario`` and the names of the elements the simulator uses.

    Every body starts at the world origin; ``Simulator.reset`` places them.
    """
    n = scenario.robots.count
    bodies: list[str] = []
    actuators: list[str] = []
    tendons: list[str] = []
    for i in range(n):
        make = _planar_car if params.planar_cars else _wheeled_car
        b, a, t = make(i, scenario.robots.car, params)
        bodies.append(b)
        actuators.extend(a)
        tendons.extend(t)
    obj_body, n_feet = _object_body(scenario, params)
    pairs, bumper_pairs, support_pairs = _contact_pairs(scenario, params, n_feet)
    xmin, ymin, xmax, ymax = scenario.bounds
    span = max(xmax - xmin, ymax - ymin) + 4.0
    xml = f"""<mujoco model={quoteattr("carpush_" + scenario.name)}>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(params.timestep)}" integrator="implicitfast" cone="elliptic" jacobian="sparse"
          impratio="10" gravity="0 0 {_f(-GRAVITY)}"/>
  <visual>
    <global offwidth="1920" offheight="1080"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <default><geom friction="0.5 0.005 0.0001"/></default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.9 0.9 0.9" rgb2="0.75 0.75 0.75"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="{_vec(span / 0.5, span / 0.5)}"/>
  </asset>
  <worldbody>
    <light pos="{_vec((xmin + xmax) / 2, (ymin + ymax) / 2, 6)}" dir="0 0 -1" directional="true"
           diffuse="0.4 0.4 0.4" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="{_vec(span, span, 0.1)}"
          pos="{_vec((xmin + xmax) / 2, (ymin + ymax) / 2, 0)}" material="grid" {_NO_COLLIDE}/>
    {"".join(_static_geoms(scenario, params))}
    {obj_body}
    {"".join(bodies)}
  </worldbody>
  <tendon>{"".join(tendons)}</tendon>
  <contact>{"".join(pairs)}</contact>
  <actuator>{"".join(actuators)}</actuator>
</mujoco>"""
    return xml, _world_names(n, params, bumper_pairs, support_pairs)


def _object_body(scenario: Scenario, params: SimParams) -> tuple[str, int]:
    """The object's body XML (slide x, y, z and yaw joints; the box; its support feet on
    springs, :func:`support_grid`) and the number of feet. The feet carry
    ``_FOOT_MASS_FRACTION`` of the mass, and their springs sink ``_FOOT_DEFLECTION`` m under
    the rest of it."""
    obj = scenario.object
    sx, sy, sz = obj.size
    grid = support_grid(sx, sy, params)
    n_feet = len(grid)
    foot_mass = _FOOT_MASS_FRACTION * obj.mass / n_feet
    body_mass = obj.mass - n_feet * foot_mass
    spring = (body_mass * GRAVITY / n_feet) / _FOOT_DEFLECTION
    damping = _FOOT_DAMPING_RATIO * 2.0 * math.sqrt(spring * body_mass / n_feet)
    # Yaw inertia of the whole object is the box's; the feet carry their point-mass share.
    izz = obj.mass * (sx**2 + sy**2) / 12 - foot_mass * sum(x * x + y * y for x, y in grid)
    support = "".join(
        f'<body name="foot{k}" pos="{_vec(x, y, -sz / 2 + _SUPPORT_RADIUS)}">'
        f'<joint name="foot{k}_z" type="slide" axis="0 0 1" stiffness="{_f(spring)}" '
        f'damping="{_f(damping)}" springref="{_f(-_FOOT_DEFLECTION)}"/>'
        f'<geom name="support{k}" type="sphere" size="{_f(_SUPPORT_RADIUS)}" '
        f'mass="{_f(foot_mass)}" {_NO_COLLIDE} group="3"/></body>'
        for k, (x, y) in enumerate(grid)
    )
    body = f"""
    <body name="object" pos="0 0 {_f(sz / 2)}">
      <joint name="object_x" type="slide" axis="1 0 0"/>
      <joint name="object_y" type="slide" axis="0 1 0"/>
      <joint name="object_z" type="slide" axis="0 0 1"/>
      <joint name="object_yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{_f(body_mass)}" diaginertia="{_vec(izz, izz, izz)}"/>
      <geom name="object_box" type="box" size="{_vec(sx / 2, sy / 2, sz / 2)}" mass="0"
            {_COLLIDE} rgba="0.85 0.75 0.55 1"/>
      {support}
    </body>"""
    return body, n_feet


def _static_geoms(scenario: Scenario, params: SimParams) -> list[str]:
    """Geoms of the obstacles (``_OBSTACLE_HEIGHT`` m tall) and, with ``params.walls``, of the
    four walls just outside the bounds."""
    statics: list[str] = []
    for k, ob in enumerate(scenario.obstacles):
        cx, cy = ob.center
        if ob.kind == "box":
            statics.append(
                f'<geom name="obstacle{k}" type="box" pos="{_vec(cx, cy, _OBSTACLE_HEIGHT / 2)}" '
                f'euler="{_vec(0, 0, ob.yaw)}" '
                f'size="{_vec(ob.size[0] / 2, ob.size[1] / 2, _OBSTACLE_HEIGHT / 2)}" '
                f'{_COLLIDE} rgba="0.5 0.5 0.5 1"/>'
            )
        else:
            statics.append(
                f'<geom name="obstacle{k}" type="cylinder" '
                f'pos="{_vec(cx, cy, _OBSTACLE_HEIGHT / 2)}" '
                f'size="{_vec(ob.radius, _OBSTACLE_HEIGHT / 2)}" {_COLLIDE} rgba="0.5 0.5 0.5 1"/>'
            )
    if params.walls:
        xmin, ymin, xmax, ymax = scenario.bounds
        w, h = _WALL_THICKNESS, _WALL_HEIGHT
        cxm, cym = (xmin + xmax) / 2, (ymin + ymax) / 2
        hx, hy = (xmax - xmin) / 2 + w, (ymax - ymin) / 2 + w
        for name, pos, size in (
            ("wall_s", (cxm, ymin - w / 2), (hx, w / 2)),
            ("wall_n", (cxm, ymax + w / 2), (hx, w / 2)),
            ("wall_w", (xmin - w / 2, cym), (w / 2, hy)),
            ("wall_e", (xmax + w / 2, cym), (w / 2, hy)),
        ):
            statics.append(
                f'<geom name="{name}" type="box" pos="{_vec(pos[0], pos[1], h / 2)}" '
                f'size="{_vec(size[0], size[1], h / 2)}" {_COLLIDE} rgba="0.6 0.6 0.65 1"/>'
            )
    return statics


def _contact_pairs(
    scenario: Scenario, params: SimParams, n_feet: int
) -> tuple[list[str], list[str], list[str]]:
    """The explicit contact pairs' XML (support feet - floor at the ground friction, bumpers -
    object at the contact friction, wheels - floor), and the names of the bumper and the
    support pairs."""
    mu_g = scenario.object.mu_ground
    mu_c = scenario.robots.mu_contact
    pairs: list[str] = []
    support_pairs = []
    for k in range(n_feet):
        support_pairs.append(f"support_floor{k}")
        pairs.append(
            f'<pair name="support_floor{k}" geom1="support{k}" geom2="floor" condim="3" '
            f'solreffriction="{_vec(-0.01, -_SUPPORT_FRICTION_DAMPING)}" '
            f'friction="{_friction(mu_g)}"/>'
        )
    bumper_pairs = []
    for i in range(scenario.robots.count):
        bumper_pairs.append(f"bumper_object{i}")
        pairs.append(
            f'<pair name="bumper_object{i}" geom1="car{i}_bumper" geom2="object_box" condim="3" '
            f'friction="{_friction(mu_c)}"/>'
        )
        if not params.planar_cars:
            for tag in _WHEELS:
                pairs.append(
                    f'<pair geom1="car{i}_wheel_{tag}" geom2="floor" condim="3" solref="0.01 1" '
                    f'friction="{_friction(params.mu_wheel)}"/>'
                )
    return pairs, bumper_pairs, support_pairs


def _world_names(
    n: int, params: SimParams, bumper_pairs: list[str], support_pairs: list[str]
) -> WorldNames:
    """The names of the bodies, actuators and contact pairs of ``n`` cars."""
    planar = params.planar_cars
    return WorldNames(
        car_bodies=tuple(f"car{i}" for i in range(n)),
        steer_actuators=tuple((f"car{i}_steer_l", f"car{i}_steer_r") for i in range(n))
        if not planar
        else (),
        drive_actuators=tuple(f"car{i}_drive" for i in range(n)) if not planar else (),
        planar_actuators=tuple((f"car{i}_vx", f"car{i}_vy", f"car{i}_wz") for i in range(n))
        if planar
        else (),
        bumper_pairs=tuple(bumper_pairs),
        support_pairs=tuple(support_pairs),
    )


def build_model(scenario: Scenario, params: SimParams) -> tuple[mujoco.MjModel, WorldNames]:
    """Compile the MJCF of :func:`build_mjcf` into a MuJoCo model."""
    xml, names = build_mjcf(scenario, params)
    return mujoco.MjModel.from_xml_string(xml), names
