"""The adapter's ROS topic selection (``--car-name`` and the topic flags), without ROS; the ROS
backends themselves are tested against a real rosmaster in test_ros1_adapter.py."""

from __future__ import annotations

import pytest

from carpush_common.errors import CarpushError
from services.mushr_adapter import build_parser, car_topics
from services.mushr_ros import Topics


def topics(*flags: str) -> Topics:
    return car_topics(build_parser().parse_args(["--id", "0", *flags]))


def test_default_topics_are_mushrs_and_follow_the_car_name() -> None:
    assert topics() == Topics(
        pose="/car/car_pose",
        odom="/car/vesc/odom",
        cmd="/car/mux/ackermann_cmd_mux/input/navigation",
        safety="/car/mux/ackermann_cmd_mux/input/safety",
        mux_output="/car/mux/ackermann_cmd_mux/output",
        teleop="/car/mux/ackermann_cmd_mux/input/teleop",
    )
    t = topics("--car-name", "car1")
    assert t.pose == "/car1/car_pose" and t.safety == "/car1/mux/ackermann_cmd_mux/input/safety"
    assert t.teleop == "/car1/mux/ackermann_cmd_mux/input/teleop"
    assert topics("--teleop-topic", "").teleop is None  # the dry run then does not watch it


def test_topic_flags_override_and_empty_odometry_turns_it_off() -> None:
    t = topics("--car-name", "car1", "--pose-topic", "/car1/particle_filter/inferred_pose")
    assert t.pose == "/car1/particle_filter/inferred_pose" and t.odom == "/car1/vesc/odom"
    assert topics("--odom-topic", "").odom is None


@pytest.mark.parametrize("flag", ["--cmd-topic", "--safety-topic", "--pose-topic"])
def test_a_car_without_a_mux_input_or_a_pose_is_refused(flag: str) -> None:
    with pytest.raises(CarpushError):
        topics(flag, "")
