"""Write deploy/foxglove/carpush-layout.json, the Foxglove layout for carpush recordings and the
live view (built with foxglove-sdk's layout types, so it follows Foxglove's own format).

Usage: python deploy/foxglove/make_layout.py [OUT.json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).with_name("carpush-layout.json")


def layout() -> fl.Layout:
    scene = fl.ThreeDeePanel(
        title="scene: arena, object, cars, planned path, contact forces",
        config=fl.ThreeDeeConfig(
            fixed_frame="world",
            follow_tf="world",
            follow_mode="follow-none",
            topics={
                "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
        ),
    )
    object_plot = fl.PlotPanel(
        title="object pose (m, rad)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/object/state.pose[0]", label="x"),
                fl.PlotSeries(value="/object/state.pose[1]", label="y"),
                fl.PlotSeries(value="/object/state.pose[2]", label="theta"),
            ]
        ),
    )
    speeds = fl.PlotPanel(
        title="car speed: measured and commanded (m/s)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/car/0/state.speed", label="car 0"),
                fl.PlotSeries(value="/car/1/state.speed", label="car 1"),
                fl.PlotSeries(value="/car/0/cmd.speed", label="car 0 command"),
                fl.PlotSeries(value="/car/1/cmd.speed", label="car 1 command"),
            ]
        ),
    )
    tracking = fl.PlotPanel(
        title="car tracking error (m)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/car/0/status.tracking_error_m", label="car 0"),
                fl.PlotSeries(value="/car/1/status.tracking_error_m", label="car 1"),
            ]
        ),
    )
    mission = fl.StateTransitionsPanel(
        title="mission state",
        config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value="/mission/status.state", label="mission")]
        ),
    )
    status = fl.RawMessagesPanel(
        title="mission status", config=fl.RawMessagesConfig(topic_path="/mission/status")
    )
    estop = fl.RawMessagesPanel(title="e-stops", config=fl.RawMessagesConfig(topic_path="/estop"))
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=scene),
                fl.SplitItem(
                    proportion=2,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[
                            fl.SplitItem(content=object_plot),
                            fl.SplitItem(content=speeds),
                            fl.SplitItem(content=tracking),
                            fl.SplitItem(content=mission),
                            fl.SplitItem(
                                content=fl.SplitContainer(
                                    direction="row",
                                    items=[
                                        fl.SplitItem(content=status),
                                        fl.SplitItem(content=estop),
                                    ],
                                )
                            ),
                        ],
                    ),
                ),
            ],
        )
    )


def main() -> int:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else OUT
    out.write_text(json.dumps(json.loads(layout().to_json()), indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
