"""Pictures of a :class:`~carpush_common.sim.world.Simulator`: offscreen PNG and video, and the
interactive MuJoCo viewer.

Offscreen rendering needs an OpenGL backend without a display: ``MUJOCO_GL=egl`` (Mesa's
llvmpipe through libEGL, picked by default when there is no display, see ``carpush_common.sim``)
or ``MUJOCO_GL=osmesa`` (Debian's libosmesa6). Video files (.mp4, .gif) need the optional
``video`` extra (imageio, imageio-ffmpeg); without it, :class:`VideoWriter` can still write
numbered PNG frames into a folder.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from carpush_common.errors import SimulationError
from carpush_common.sim.world import Simulator

_FOVY_DEG = 45.0  # MuJoCo's default free-camera field of view


@dataclass(frozen=True)
class Overlay:
    """Markers drawn into a rendered scene (no physics): the goal outline of the object
    (``goal`` world pose x, y, theta, ``goal_size`` its x and y extent, m) and a path
    (``path`` ``(K, 2)`` world points, m) drawn as thin segments."""

    goal: tuple[float, float, float] | None = None
    goal_size: tuple[float, float] = (0.1, 0.8)
    path: NDArray[np.float64] | None = None
    goal_rgba: tuple[float, float, float, float] = (0.2, 0.8, 0.2, 0.45)
    path_rgba: tuple[float, float, float, float] = (0.05, 0.05, 0.05, 1.0)

    def add_to(self, scene: mujoco.MjvScene) -> None:
        """Append the markers to ``scene`` (as many as it has room for)."""

        def new_geom() -> Any:
            if scene.ngeom >= scene.maxgeom:
                return None
            g = scene.geoms[scene.ngeom]
            scene.ngeom += 1
            return g

        if self.goal is not None:
            g = new_geom()
            if g is not None:
                x, y, th = self.goal
                c, s = math.cos(th), math.sin(th)
                mat = np.array([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0])
                mujoco.mjv_initGeom(
                    g,
                    mujoco.mjtGeom.mjGEOM_BOX,
                    np.array([self.goal_size[0] / 2, self.goal_size[1] / 2, 0.003]),
                    np.array([x, y, 0.004]),
                    mat,
                    np.array(self.goal_rgba, dtype=np.float32),
                )
        if self.path is not None and len(self.path) >= 2:
            pts = np.asarray(self.path, dtype=float)
            step = max(1, len(pts) // 200)
            pts = np.vstack([pts[::step], pts[-1:]])
            for a, b in itertools.pairwise(pts):
                g = new_geom()
                if g is None:
                    break
                mujoco.mjv_initGeom(
                    g,
                    mujoco.mjtGeom.mjGEOM_CAPSULE,
                    np.zeros(3),
                    np.zeros(3),
                    np.eye(3).ravel(),
                    np.array(self.path_rgba, dtype=np.float32),
                )
                mujoco.mjv_connector(
                    g,
                    mujoco.mjtGeom.mjGEOM_CAPSULE,
                    0.008,
                    np.array([a[0], a[1], 0.01]),
                    np.array([b[0], b[1], 0.01]),
                )


def annotate(frame: NDArray[np.uint8], lines: Sequence[str]) -> NDArray[np.uint8]:
    """``frame`` ``(height, width, 3)`` RGB with ``lines`` of text in a white box, top left."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    width = 8 + 6 * max((len(t) for t in lines), default=0)
    draw.rectangle((4, 4, max(250, width), 8 + 14 * len(lines)), fill=(255, 255, 255))
    for k, text in enumerate(lines):
        draw.text((8, 6 + 14 * k), text, fill=(0, 0, 0))
    return np.asarray(img, dtype=np.uint8)


def scenario_overlay(
    goal: Sequence[float], size: Sequence[float], path: NDArray[np.float64] | None
) -> Overlay:
    """The goal outline (object pose ``goal``, extents ``size`` m) and the planned path
    ``(K, >=2)`` world poses: what every video of a push draws."""
    return Overlay(
        goal=(float(goal[0]), float(goal[1]), float(goal[2])),
        goal_size=(float(size[0]), float(size[1])),
        path=None if path is None else np.asarray(path, dtype=float)[:, :2],
    )


def push_caption(
    title: str, t: float, object_pose: Sequence[float] | NDArray[np.float64], goal: Sequence[float]
) -> list[str]:
    """The caption of a push video's frame: its title, the time (s) and the object's distance
    to the goal (m)."""
    err = math.hypot(object_pose[0] - goal[0], object_pose[1] - goal[1])
    return [title, f"t = {t:6.2f} s   error to goal {err:.3f} m"]


class SimRenderer:
    """Offscreen top-down camera over a simulator, world x to the right and y up in the image.

    ``view_size`` (m) is the height of the visible floor patch; with ``follow_object`` the camera
    centres on the object every frame, otherwise on ``center`` (world x, y). Use as a context
    manager or call :meth:`close`.
    """

    def __init__(
        self,
        sim: Simulator,
        width: int = 640,
        height: int = 480,
        view_size: float = 4.0,
        follow_object: bool = True,
        center: tuple[float, float] | None = None,
    ) -> None:
        if width < 16 or height < 16 or width > 1920 or height > 1080:
            raise SimulationError(
                f"image size must be within 16..1920 x 16..1080, got {width}x{height}"
            )
        if not (view_size > 0 and math.isfinite(view_size)):
            raise SimulationError(f"view_size must be positive, got {view_size}")
        self.sim = sim
        self.follow_object = follow_object
        xmin, ymin, xmax, ymax = sim.scenario.bounds
        self.center = center if center is not None else ((xmin + xmax) / 2, (ymin + ymax) / 2)
        try:
            self._renderer = mujoco.Renderer(sim.model, height=height, width=width)
        except Exception as err:  # GL setup failures come as several exception types
            raise SimulationError(
                f"cannot create an offscreen OpenGL context (MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL', '')!r}): {err}. Headless: set MUJOCO_GL=egl "
                "(needs libegl1) or MUJOCO_GL=osmesa (apt-get install libosmesa6) before "
                "importing carpush_common.sim"
            ) from err
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.elevation = -90.0
        self._camera.azimuth = 90.0
        self._camera.distance = view_size / (2.0 * math.tan(math.radians(_FOVY_DEG) / 2))
        self._closed = False

    def frame(self, overlay: Overlay | None = None) -> NDArray[np.uint8]:
        """The current view, ``(height, width, 3)`` RGB, with ``overlay``'s markers drawn in."""
        if self._closed:
            raise SimulationError("renderer is closed")
        if self.follow_object:
            x, y, _ = self.sim.object_pose()
        else:
            x, y = self.center
        self._camera.lookat[:] = (x, y, 0.0)
        self._renderer.update_scene(self.sim.data, camera=self._camera)
        if overlay is not None:
            overlay.add_to(self._renderer.scene)
        return np.asarray(self._renderer.render(), dtype=np.uint8)

    def save_png(self, path: str | Path) -> Path:
        """Write the current view to a PNG file and return its path."""
        return write_png(self.frame(), path)

    def close(self) -> None:
        """Free the GL context; safe to call twice."""
        if not self._closed:
            self._renderer.close()
            self._closed = True

    def __enter__(self) -> SimRenderer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def write_png(image: NDArray[np.uint8], path: str | Path) -> Path:
    """Write an ``(H, W, 3)`` RGB image as PNG (Pillow, which matplotlib already requires)."""
    from PIL import Image

    p = Path(path)
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(p, format="PNG")
    return p


class VideoWriter:
    """Frames to a video file: ``.mp4`` (H.264 through imageio-ffmpeg) or ``.gif`` (imageio),
    or, for a path without suffix, numbered PNGs ``frame_00000.png ...`` in that folder.

    ``fps`` is the playback rate (frames per second). Use as a context manager or call
    :meth:`close`; close is safe to call twice.
    """

    def __init__(self, path: str | Path, fps: float = 20.0) -> None:
        if not (fps > 0 and math.isfinite(fps)):
            raise SimulationError(f"fps must be positive, got {fps}")
        self.path = Path(path)
        self.fps = fps
        self.frames = 0
        self._writer: Any = None
        suffix = self.path.suffix.lower()
        if suffix in (".mp4", ".gif"):
            try:
                import imageio.v2 as imageio
            except ImportError as err:
                raise SimulationError(
                    f"writing {suffix} needs imageio (pip install 'carpush[video]'); "
                    "or give a folder path to write PNG frames"
                ) from err
            try:
                if suffix == ".mp4":
                    # macro_block_size 1 keeps odd frame sizes; yuv420p plays everywhere.
                    self._writer = imageio.get_writer(
                        self.path,
                        fps=fps,
                        codec="libx264",
                        macro_block_size=1,
                        pixelformat="yuv420p",
                    )
                else:
                    self._writer = imageio.get_writer(
                        self.path, mode="I", duration=1000.0 / fps, loop=0
                    )
            except OSError as err:
                raise SimulationError(f"cannot write {self.path}: {err.strerror or err}") from err
        elif suffix == "":
            try:
                self.path.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise SimulationError(f"cannot make {self.path}: {err.strerror or err}") from err
        else:
            raise SimulationError(f"unsupported video type {suffix!r} (use .mp4, .gif or a folder)")
        self._closed = False

    def add(self, frame: NDArray[np.uint8]) -> None:
        """Append one ``(H, W, 3)`` RGB frame."""
        if self._closed:
            raise SimulationError("video writer is closed")
        if self._writer is not None:
            self._writer.append_data(np.asarray(frame, dtype=np.uint8))
        else:
            write_png(frame, self.path / f"frame_{self.frames:05d}.png")
        self.frames += 1

    def close(self) -> None:
        if not self._closed:
            if self._writer is not None:
                self._writer.close()
            self._closed = True

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def record_video(
    sim: Simulator,
    path: str | Path,
    controller: Callable[[Simulator], ArrayLike],
    duration: float,
    fps: float = 20.0,
    width: int = 640,
    height: int = 480,
    view_size: float = 4.0,
) -> int:
    """Run ``sim`` for ``duration`` seconds, asking ``controller(sim)`` for the ``(N, 2)`` commands
    every control period, and write a top-down video following the object. Returns the number of
    frames written. The simulator must have been reset.
    """
    period = sim.params.control_period
    every = max(1, round(1.0 / (fps * period)))
    steps = round(duration / period)
    with (
        SimRenderer(sim, width, height, view_size) as renderer,
        VideoWriter(path, fps=1.0 / (every * period)) as video,
    ):
        video.add(renderer.frame())
        for k in range(1, steps + 1):
            sim.step(controller(sim))
            if k % every == 0:
                video.add(renderer.frame())
        return video.frames


def display_available() -> bool:
    """True when an X11 or Wayland display is set (needed by the interactive viewer)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view(sim: Simulator, controller: Callable[[Simulator], ArrayLike] | None = None) -> None:
    """Open MuJoCo's interactive viewer on ``sim`` and, with a ``controller``, run it in real time
    until the window is closed. Raises :class:`SimulationError` without a display."""
    if not display_available():
        raise SimulationError(
            "no display: the interactive viewer needs DISPLAY or WAYLAND_DISPLAY; without one, "
            "render offscreen to a video file (SimRenderer, record_video)"
        )
    import time

    import mujoco.viewer

    with mujoco.viewer.launch_passive(sim.model, sim.data) as handle:
        period = sim.params.control_period
        next_t = time.monotonic()
        while handle.is_running():
            if controller is not None:
                sim.step(controller(sim))
            handle.sync()
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))


def view_states(
    sim: Simulator,
    states: Sequence[tuple[ArrayLike, Sequence[float]]],
    period: float,
    overlay: Overlay | None = None,
) -> None:
    """Play recorded ``states`` (car poses ``(N, 3)``, object pose) in MuJoCo's interactive
    viewer, one every ``period`` seconds, until the end or until the window is closed; raises
    :class:`SimulationError` without a display."""
    if not display_available():
        raise SimulationError(
            "no display: the interactive viewer needs DISPLAY or WAYLAND_DISPLAY; "
            "use --video for a headless picture"
        )
    import time

    import mujoco.viewer

    with mujoco.viewer.launch_passive(sim.model, sim.data) as handle:
        if overlay is not None:
            with handle.lock():
                handle.user_scn.ngeom = 0
                overlay.add_to(handle.user_scn)
        next_t = time.monotonic()
        for cars, obj in states:
            if not handle.is_running():
                break
            with handle.lock():
                sim.show_state(cars, obj)
            handle.sync()
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
