"""Offscreen rendering (headless OpenGL through MUJOCO_GL=egl or osmesa), video files, viewer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from carpush_common.config import Scenario
from carpush_common.errors import SimulationError
from carpush_common.sim import Simulator, car_poses_for_contacts, rear_face_contacts
from carpush_common.sim.params import SimParams
from carpush_common.sim.render import SimRenderer, VideoWriter, record_video, view

_OBJECT_RGB = np.array([0.85, 0.75, 0.55]) * 255  # object_box rgba in mjcf


def _sim() -> Simulator:
    sc = Scenario(name="render")
    sim = Simulator(sc, SimParams())
    sim.reset(
        0, car_poses_for_contacts(rear_face_contacts(sc, (-0.2, 0.2)), (0, 0, 0), sc.robots.car)
    )
    return sim


def _object_pixels(image: np.ndarray) -> np.ndarray:
    """Mask of pixels close to the object's colour (lit from above, so within a band)."""
    ratio = image.astype(float) / np.maximum(image.astype(float).max(axis=2, keepdims=True), 1)
    target = _OBJECT_RGB / _OBJECT_RGB.max()
    return np.all(np.abs(ratio - target) < 0.06, axis=2) & (image.max(axis=2) > 60)


def test_png_shows_the_object_at_the_image_centre_when_following_it(tmp_path: Path) -> None:
    sim = _sim()
    for _ in range(10):
        sim.step([[0.3, 0.0], [0.3, 0.0]])
    with SimRenderer(sim, width=320, height=240, view_size=2.0) as renderer:
        image = renderer.frame()
        path = renderer.save_png(tmp_path / "frame.png")
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    mask = _object_pixels(image)
    # The 0.1 x 0.8 m object spans about 12 x 96 pixels at 120 px/m; x right, y up.
    rows, cols = np.nonzero(mask)
    assert 600 < mask.sum() < 3000
    assert abs(cols.mean() - 160) < 5 and abs(rows.mean() - 120) < 5
    assert np.ptp(rows) > 4 * np.ptp(cols)  # long side along world y = image vertical
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    renderer.close()  # closing twice is fine


def test_video_frames_to_a_folder_and_to_mp4(tmp_path: Path) -> None:
    sim = _sim()
    frames = record_video(
        sim,
        tmp_path / "frames",
        lambda s: [[0.3, 0.1], [0.3, 0.1]],
        1.0,
        fps=10,
        width=160,
        height=120,
    )
    assert frames == 11  # the first frame plus one per 0.1 s
    assert len(list((tmp_path / "frames").glob("frame_*.png"))) == 11
    imageio = pytest.importorskip(
        "imageio.v2", reason="the optional 'video' extra is not installed"
    )
    pytest.importorskip("imageio_ffmpeg")
    with (
        SimRenderer(sim, width=160, height=120) as renderer,
        VideoWriter(tmp_path / "v.mp4", fps=10) as video,
    ):
        for _ in range(5):
            sim.step([[0.3, 0.1], [0.3, 0.1]])
            video.add(renderer.frame())
    read = imageio.mimread(tmp_path / "v.mp4")
    assert len(read) == 5 and read[0].shape == (120, 160, 3)


def test_unsupported_video_type_and_viewer_without_display_raise(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(SimulationError, match="unsupported"):
        VideoWriter(tmp_path / "x.avi")
    for name in ("v.mp4", "v.gif"):
        with pytest.raises(SimulationError, match="cannot write"):
            VideoWriter(tmp_path / "no-such-dir" / name)
    (tmp_path / "file").write_text("")
    with pytest.raises(SimulationError, match="cannot make"):
        VideoWriter(tmp_path / "file" / "frames")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(SimulationError, match="no display"):
        view(_sim())


def _captioned(image: np.ndarray) -> bool:
    """The caption box: white top left with dark text in it."""
    box = image[6:30, 6:240].astype(int)
    white = np.all(box > 245, axis=2).mean()
    dark = np.all(box < 80, axis=2).mean()
    return bool(white > 0.6 and dark > 0.01)


def test_every_push_video_draws_the_goal_path_and_a_caption(tmp_path: Path) -> None:
    from carpush_common.sim.render import annotate, push_caption, scenario_overlay

    sim = _sim()
    goal = (1.0, 0.0, 0.0)
    path = np.array([[x, 0.0, 0.0] for x in np.linspace(0.0, 1.0, 21)])
    with SimRenderer(sim, width=320, height=240, view_size=3.0, follow_object=False) as renderer:
        bare = renderer.frame()
        drawn = renderer.frame(scenario_overlay(goal, (0.1, 0.8), path))
    greenish = lambda im: (im[..., 1].astype(int) - im[..., 0] > 40).sum()  # noqa: E731
    assert greenish(drawn) > greenish(bare) + 200  # the goal outline
    caption = push_caption("case1", 1.5, (0.4, 0.0, 0.0), goal)
    assert caption[1] == "t =   1.50 s   error to goal 0.600 m"
    assert not _captioned(bare) and _captioned(annotate(drawn, caption))


def test_carpush_render_frames_carry_the_caption(tmp_path: Path) -> None:
    from PIL import Image

    from tests.support import carpush

    out = tmp_path / "frames"
    proc = carpush(
        "render",
        "scenarios/case1.toml",
        "--out",
        str(out),
        "--max-time",
        "0.2",
        "--samples",
        "64",
        "--width",
        "320",
        "--height",
        "240",
    )
    assert proc.returncode == 0, proc.stderr
    frames = sorted(out.glob("*.png"))
    assert frames and _captioned(np.asarray(Image.open(frames[-1]).convert("RGB")))
