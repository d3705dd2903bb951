"""Results never lost on a full disk: a real full file system (a tmpfs mounted just for the
test; skipped where this user cannot mount one) under the run's writers and the recorder."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from carpush_common.config import load_scenario
from services import report
from services.cli.run import TrialKeeper
from services.recording import McapRecorder, load_recording
from tests.services.test_foxglove import CASE1
from tests.services.test_report import _record
from tests.support import a_trial_result

pytestmark = pytest.mark.e2e  # a real file system filled up, and figures drawn on it


@contextlib.contextmanager
def tiny_disk(size_kb: int) -> Iterator[Path]:
    """A tmpfs of ``size_kb`` kB mounted on a fresh directory (root only), unmounted after."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    where = Path(tempfile.mkdtemp(prefix="carpush-full-"))
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=False)
        with contextlib.suppress(OSError):
            where.rmdir()


def fill(folder: Path, leave: int = 0) -> None:
    """Fill the file system of ``folder`` up to ``leave`` bytes."""
    with open(folder / "ballast", "wb", buffering=0) as f:
        with contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 4096)
        os.fsync(f.fileno())
    if leave:
        os.truncate(folder / "ballast", max(0, (folder / "ballast").stat().st_size - leave))


def test_a_full_disk_keeps_what_fits_and_names_what_does_not() -> None:
    scenario = load_scenario(CASE1)
    records = [_record(s, 0.01 * s) for s in range(3)]
    trials = [a_trial_result(r.seed) for r in records]
    result: dict[str, Any] = {"trials": [t.to_dict() for t in trials], "big": "x" * 2000}
    with tiny_disk(256) as disk:
        keeper = TrialKeeper(disk / "trials")
        assert keeper.trial(0, trials[0]) == []
        fill(disk, leave=16 * 1024)  # room for result.json, not for the paths and the figure
        said = keeper.trial(1, trials[1]) + keeper.trial(2, trials[2])
        wrote, errors = report.write_run(disk, scenario, result, records)
        assert disk / "result.json" in wrote
        assert json.loads((disk / "result.json").read_text()) == result
        assert errors and all("No space left on device" in e for e in errors), errors
        assert not (disk / "result.json.tmp").exists()

        fill(disk)  # nothing fits: nothing written, nothing raised, the old file intact
        result2 = {**result, "big": "y" * 8000}
        wrote, errors = report.write_run(disk, scenario, result2, records)
        assert disk / "result.json" not in wrote
        assert any("result.json" in e for e in errors)
        assert json.loads((disk / "result.json").read_text()) == result
        said += keeper.trial(7, a_trial_result(7, reason="z" * 8000))
        said += keeper.trial(8, a_trial_result(8, reason="z" * 8000))
        # told once, at the first failure; every failure counted
        assert len(said) == 1 and "No space left on device" in said[0], said
        assert "kept in memory" in said[0] and keeper.errors >= 2


def test_a_recording_on_a_full_disk_says_so_and_what_it_wrote_can_be_read() -> None:
    with tiny_disk(512) as disk:
        path = disk / "run.mcap"
        with McapRecorder(path, {"fleet": "f"}) as rec:
            deadline = time.monotonic() + 30
            i = 0
            while rec.failed is None and time.monotonic() < deadline:
                rec.put("carpush/f/car/0/state", "msgpack", os.urandom(512), None)
                i += 1
                if i % 50 == 0:  # about 100 kB/s: the file fills in several chunks
                    time.sleep(0.25)
        assert rec.failed is not None and "No space left" in rec.failed
        assert rec.counts["write_errors"] + rec.counts["flush_errors"] > 0
        # what reached the disk before it filled is readable (complete or cut short)
        got = load_recording(path)
        assert 0 < len(got.messages) < i


def test_carpush_run_on_a_disk_that_fills_mid_run_loses_no_finished_trial() -> None:
    """``carpush run --trials 2`` on a tmpfs that the test fills up as the first trial ends:
    the run says so at once, finishes, and every finished trial's result is in result.json
    or, when that cannot be written, on stdout; no traceback."""
    import signal
    import sys

    from tests.support import ROOT

    with tiny_disk(64 * 1024) as disk:
        out = disk / "out"
        proc = subprocess.Popen(
            [
                *(sys.executable, "-m", "services.cli", "run", str(CASE1), "--out", str(out)),
                *("--trials", "2", "--samples", "256"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            start_new_session=True,
        )
        assert proc.stdout is not None and proc.stderr is not None
        try:
            lines = []
            for line in proc.stdout:
                lines.append(line)
                if "trial 1/2 (seed" in line and "wall s" in line:
                    break
            else:
                raise AssertionError("the first trial never ended:\n" + "".join(lines))
            fill(disk)  # the second trial runs on a full disk
            rest, err = proc.communicate(timeout=600)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        stdout = "".join(lines) + rest
        assert "Traceback" not in err, err
        assert proc.returncode == 1, (proc.returncode, stdout, err)
        assert "No space left on device" in err, err
        if (out / "result.json").exists() and "result.json follows on stdout" not in err:
            result = json.loads((out / "result.json").read_text())
        else:
            assert "result.json follows on stdout" in err, err
            result = json.loads(stdout[stdout.index("\n{") + 1 : stdout.rindex("}") + 1])
        assert [t["seed"] for t in result["trials"]] == [0, 1], result["trials"]
        # the recording on the same disk failed too, and said so
        assert "the recording" in err and "run.mcap failed" in err, err
        (rec,) = result["recordings"]
        assert rec["write_errors"] > 0 and "No space left" in rec["error"], rec
        assert (out / "trials" / "seed-0.json").exists()  # written before the disk filled
