"""Figures: the planned path with footprints, contacts and forces (like the paper's Fig. 6)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon

from carpush_common.config import CarModel, Obstacle, Scenario
from carpush_common.geometry import (
    centered_rectangle,
    integrate_twist,
    rectangle,
    transform_points,
)
from carpush_common.mission.plan_legs import split_legs
from carpush_common.planning.plan import Plan, Segment

FORCE_ARROW_M = 0.4  # m of arrow for a car's largest pushing force
START_COLOR = "tab:blue"
GOAL_COLOR = "tab:green"


def draw_arena(ax: Axes, scenario: Scenario) -> None:
    """Arena bounds and obstacles, in world coordinates (m)."""
    xmin, ymin, xmax, ymax = scenario.bounds
    ax.add_patch(Polygon(rectangle(xmin, xmax, ymin, ymax), fill=False, ec="black", lw=1.0))
    for obs in scenario.obstacles:
        ax.add_patch(obstacle_patch(obs))
    ax.set_xlim(xmin - 0.2, xmax + 0.2)
    ax.set_ylim(ymin - 0.2, ymax + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def obstacle_patch(obs: Obstacle) -> Polygon | Circle:
    if obs.kind == "circle":
        return Circle(obs.center, obs.radius, color="0.55")
    poly = transform_points((obs.center[0], obs.center[1], obs.yaw), centered_rectangle(*obs.size))
    return Polygon(poly, color="0.55")


def object_polygon(scenario: Scenario, pose: Sequence[float]) -> np.ndarray:
    sx, sy, _ = scenario.object.size
    return transform_points(pose, centered_rectangle(sx, sy))


def car_polygon(car: CarModel, pose: Sequence[float]) -> np.ndarray:
    """Chassis plus bumper outline of a car whose rear axle is at ``pose``."""
    return transform_points(
        pose,
        rectangle(
            -car.chassis_rear, car.bumper_front, -car.chassis_width / 2, car.chassis_width / 2
        ),
    )


def segment_poses(segment: Segment, spacing: float) -> list[tuple[float, float, float]]:
    """Object poses along ``segment`` every ``spacing`` metres of the centre's path (ends included)."""
    n = max(1, math.ceil(segment.length / spacing))
    return [
        integrate_twist(segment.start_pose, segment.twist, segment.duration * k / n)
        for k in range(n + 1)
    ]


def draw_plan(ax: Axes, scenario: Scenario, plan: Plan, footprint_spacing: float = 0.5) -> None:
    """Object path, footprints along it, cars at each segment's contacts and their force arrows."""
    car = scenario.robots.car
    colors = {"straight": "0.2", "left": "tab:orange", "right": "tab:purple"}
    # cars only where a leg (segments of unchanged contacts) starts: the same formation drawn
    # again at every join of a chain of segments overlapped itself
    leg_starts = {leg.first for leg in split_legs(plan)}
    for index, seg in enumerate(plan.segments):
        poses = segment_poses(seg, 0.02)
        xy = np.array([p[:2] for p in poses])
        ax.plot(xy[:, 0], xy[:, 1], color=colors.get(seg.kind, "black"), lw=1.5)
        for pose in segment_poses(seg, footprint_spacing)[1:-1]:
            ax.add_patch(Polygon(object_polygon(scenario, pose), fill=False, ec="0.6", lw=0.5))
        max_force = max(scenario.robots.max_push_force, 1e-9)
        show_cars = index in leg_starts
        for contact in seg.contacts:
            pose = contact.car_pose(seg.start_pose, car)
            if show_cars:
                ax.add_patch(
                    Polygon(car_polygon(car, pose), fill=False, ec="tab:red", lw=0.7, label="car")
                )
            start = transform_points(seg.start_pose, np.array([contact.point]))[0]
            nx, ny = contact.normal
            f_obj = np.array(
                [
                    nx * contact.f_normal - ny * contact.f_tangent,
                    ny * contact.f_normal + nx * contact.f_tangent,
                ]
            )
            c, s = math.cos(seg.start_pose[2]), math.sin(seg.start_pose[2])
            f_world = np.array([c * f_obj[0] - s * f_obj[1], s * f_obj[0] + c * f_obj[1]])
            arrow = FORCE_ARROW_M * f_world / max_force
            ax.arrow(
                start[0] - arrow[0],
                start[1] - arrow[1],
                arrow[0],
                arrow[1],
                color="tab:red",
                width=0.01,
                length_includes_head=True,
            )
    ax.add_patch(
        Polygon(object_polygon(scenario, scenario.object.start), color=START_COLOR, alpha=0.8)
    )
    ax.add_patch(
        Polygon(object_polygon(scenario, scenario.object.goal), color=GOAL_COLOR, alpha=0.8)
    )
    kinds = [k for k in colors if any(seg.kind == k for seg in plan.segments)]
    f_max = scenario.robots.max_push_force
    handles: list[Artist] = [
        Line2D([], [], color=colors[k], lw=1.5, label=f"{k} segment") for k in kinds
    ]
    handles += [
        Patch(color=START_COLOR, alpha=0.8, label="start"),
        Patch(color=GOAL_COLOR, alpha=0.8, label="goal"),
        Patch(fill=False, ec="0.6", lw=0.5, label="object along the path"),
        Patch(fill=False, ec="tab:red", lw=0.7, label="cars where contacts change"),
        Line2D(
            [],
            [],
            color="tab:red",
            marker=r"$\rightarrow$",
            ls="",
            markersize=12,
            label=f"pushing force ({FORCE_ARROW_M:g} m of arrow = {f_max:g} N, the car's limit)",
        ),
    ]
    ax.legend(handles=handles, loc="best", fontsize=7)


def save_plan_figure(path: Path, scenario: Scenario, plan: Plan) -> None:
    """Write the plan figure (PNG) to ``path``."""
    fig, ax = plt.subplots(figsize=(8, 8 * _aspect(scenario)), dpi=120)
    draw_arena(ax, scenario)
    draw_plan(ax, scenario, plan)
    ax.set_title(
        f"{plan.scenario}: path {plan.path_length:.2f} m, {len(plan.segments)} segments, "
        f"R_min object {plan.r_min_object:.2f} m"
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _aspect(scenario: Scenario) -> float:
    xmin, ymin, xmax, ymax = scenario.bounds
    return float(np.clip((ymax - ymin) / (xmax - xmin), 0.4, 1.5))
