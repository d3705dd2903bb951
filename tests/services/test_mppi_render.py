"""services/cli/render.py: case 1 pushed by two MPPI controllers in one process, rendered."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.cli.render import main

ROOT = Path(__file__).resolve().parents[2]
CASE1 = str(ROOT / "scenarios" / "case1.toml")


def _report(text: str) -> tuple[float, float]:
    m = re.search(
        r"object error against the plan ([0-9.]+) cm.*largest bumper gap ([0-9.]+) mm", text
    )
    assert m, text
    return float(m.group(1)), float(m.group(2))


def test_renders_a_short_clip_of_the_push(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frames = tmp_path / "frames"
    rc = main(
        [
            "--scenario",
            CASE1,
            "--out",
            str(frames),
            "--max-time",
            "1.0",
            "--samples",
            "256",
            "--width",
            "160",
            "--height",
            "120",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    error_cm, gap_mm = _report(out)
    assert error_cm < 3.0 and gap_mm < 10.0
    pngs = sorted(frames.glob("frame_*.png"))
    assert len(pngs) == 21  # the first frame and one per 0.05 s control step
    assert pngs[0].stat().st_size > 100


def test_rejects_a_missing_segment(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--scenario", CASE1, "--segment", "5", "--no-video"]) == 2
    assert "out of range" in capsys.readouterr().err


def test_rejects_bad_controller_settings(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--scenario", CASE1, "--samples", "0", "--no-video"]) == 2
    assert "num_samples" in capsys.readouterr().err


@pytest.mark.slow
def test_full_case1_push_ends_at_the_goal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["--scenario", CASE1, "--out", str(tmp_path / "push.mp4")])
    out = capsys.readouterr().out
    assert rc == 0, out
    error_cm, gap_mm = _report(out)
    assert error_cm < 5.0 and gap_mm < 10.0
    assert (tmp_path / "push.mp4").stat().st_size > 10_000


def test_viewer_without_a_display_is_a_clear_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["--scenario", CASE1, "--viewer", "--samples", "64"]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--out push.mp4" in err  # a command, not Python names
    assert "SimRenderer" not in err
