"""The dry run of one car before it may move (``carpush mushr --id N --check``): what was observed
in a few seconds of listening, and which checks pass (pure; the shell is services/mushr_check.py).

The dry run never drives: it publishes zeros on the mux's safety input (which holds the car still
and outranks the joystick) and nothing on navigation. Required checks: the ROS graph answers (a master for ROS 1); the pose topic publishes
fresh, valid poses at ``min_pose_rate`` Hz or more; the mux subscribes to the navigation and safety
inputs; nobody else publishes on navigation; the car stands still; the mux's output carries our
safety zeros (when the output topic has a publisher); the router answers; the fleet clock ticks
(the world bridge runs); no other adapter holds this car's driver token; the joystick does not
block navigation (nothing arrived on the mux's teleop input, priority 5 over navigation's 1, within
its 0.2 s timeout before the end: MuSHR's joy_teleop sends zeros there at 20 Hz while no button is
held, and stops only while RB, its autonomous-control deadman, is held). Advisory: odometry (the
state falls back to the speed last commanded) and a coordinator being alive.

Python 3.8 compatible (the onboard adapter's path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PreflightObservation:
    """What the dry run saw in ``window`` s. Rates in Hz, speeds in m/s, ages in s; topic peers
    are node names; ``mux_zeros`` is None when the mux's output topic has no publisher."""

    window: float
    ros: str | None  # None: the ROS graph answered; else why not
    pose_rate: float
    pose_age: float | None  # since the last pose, None: none at all
    poses_rejected: int
    odom_rate: float
    speed: float | None  # the last odometry speed
    navigation_subscribers: tuple[str, ...]
    safety_subscribers: tuple[str, ...]
    navigation_publishers: tuple[str, ...]  # besides this dry run
    mux_zeros: bool | None
    router: str | None  # None: reached; else why not
    clock_rate: float
    driver_token_taken: bool
    coordinator_alive: bool
    teleop_rate: float = 0.0  # messages on the mux's teleop input
    teleop_age: float | None = None  # since the last of them at the end, None: none at all
    teleop_publishers: tuple[str, ...] = ()


@dataclass(frozen=True)
class Check:
    """One line of the dry run's report; ``required`` checks must pass before the car moves."""

    name: str
    ok: bool
    detail: str
    required: bool = True


def preflight_checks(
    obs: PreflightObservation,
    pose_timeout: float = 0.5,
    min_pose_rate: float = 10.0,
    min_clock_rate: float = 10.0,
    max_rest_speed: float = 0.05,
    mux_timeout: float = 0.2,
) -> list[Check]:
    """The dry run's verdicts for ``obs`` (see the module)."""
    age = obs.pose_age
    teleop_live = obs.teleop_age is not None and obs.teleop_age <= mux_timeout
    who = ", ".join(obs.teleop_publishers) or "a publisher"
    fresh = age is not None and math.isfinite(age) and age <= pose_timeout
    checks = [
        Check("ROS", obs.ros is None, obs.ros or "the graph answers"),
        Check(
            "pose",
            fresh and obs.pose_rate >= min_pose_rate and obs.poses_rejected == 0,
            f"{obs.pose_rate:.0f} Hz, last {'never' if age is None else f'{age:.2f} s ago'}, "
            f"{obs.poses_rejected} rejected (need >= {min_pose_rate:.0f} Hz, fresh, valid)",
        ),
        Check(
            "mux navigation input",
            bool(obs.navigation_subscribers),
            "subscribed by " + (", ".join(obs.navigation_subscribers) or "nobody: is the mux up?"),
        ),
        Check(
            "mux safety input",
            bool(obs.safety_subscribers),
            "subscribed by " + (", ".join(obs.safety_subscribers) or "nobody: is the mux up?"),
        ),
        Check(
            "navigation free",
            not obs.navigation_publishers,
            "other publishers: " + (", ".join(obs.navigation_publishers) or "none"),
        ),
        Check(
            "car at rest",
            obs.speed is not None and abs(obs.speed) <= max_rest_speed,
            "no odometry" if obs.speed is None else f"speed {obs.speed:+.3f} m/s",
        ),
        Check(
            "mux passes safety zeros",
            obs.mux_zeros is not False,
            {None: "no mux output topic to watch", True: "zeros on its output"}.get(
                obs.mux_zeros, "its output did not carry our zeros"
            ),
        ),
        Check("router", obs.router is None, obs.router or "reached"),
        Check(
            "fleet clock",
            obs.clock_rate >= min_clock_rate,
            f"{obs.clock_rate:.0f} Hz (need >= {min_clock_rate:.0f}: is the world bridge up?)",
        ),
        Check(
            "car id free",
            not obs.driver_token_taken,
            "another adapter is alive with this id" if obs.driver_token_taken else "free",
        ),
        Check(
            "joystick",
            not teleop_live,
            (
                f"{who} sends {obs.teleop_rate:.0f} Hz on the mux's teleop input, which outranks "
                "navigation: the joystick blocks navigation (hold RB, the deadman, to drive)"
            )
            if teleop_live
            else (
                "nothing on the teleop input: navigation passes"
                if obs.teleop_age is None
                else f"teleop input quiet for {obs.teleop_age:.2f} s: navigation passes"
            ),
        ),
        Check(
            "odometry",
            obs.odom_rate > 0.0,
            f"{obs.odom_rate:.0f} Hz" if obs.odom_rate > 0 else "none: speed = last command",
            required=False,
        ),
        Check(
            "coordinator",
            obs.coordinator_alive,
            "alive" if obs.coordinator_alive else "not running (needed for a mission)",
            required=False,
        ),
    ]
    return checks


def passed(checks: list[Check]) -> bool:
    """Whether every required check passed."""
    return all(c.ok for c in checks if c.required)


def report(checks: list[Check]) -> str:
    """The checks as a table, one line each, and the verdict."""
    lines = [
        f"{'PASS' if c.ok else ('FAIL' if c.required else 'warn')}  {c.name:<24} {c.detail}"
        for c in checks
    ]
    lines.append("dry run passed: the car may move" if passed(checks) else "dry run FAILED")
    return "\n".join(lines)
