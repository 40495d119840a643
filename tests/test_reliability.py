"""Crash safety: a training killed with SIGKILL mid-run resumes to the same result."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import TINY


def _train(out, *extra):
    return [sys.executable, "-m", "pointenet.cli.main", "train", "--out", str(out), "--no-progress", "--json",
            *TINY, "train.epochs=4", *extra]


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    full = subprocess.run(_train(tmp_path / "full"), capture_output=True, text=True, env=env, timeout=600)
    assert full.returncode == 0, full.stderr
    expected = json.loads(full.stdout.strip().splitlines()[-1])

    run = tmp_path / "killed"
    proc = subprocess.Popen(_train(run), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 300
    while not (run / "log.csv").exists() or len((run / "log.csv").read_text().splitlines()) < 3:
        assert proc.poll() is None and time.time() < deadline, "training ended before it could be killed"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # during epoch 3: last.pt holds epoch 2
    proc.wait()
    assert not list(run.glob("*.tmp")) or (run / "last.pt").is_file()
    resumed = subprocess.run(_train(run, "--resume"), capture_output=True, text=True, env=env, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    got = json.loads(resumed.stdout.strip().splitlines()[-1])
    assert got["epochs"] == 4
    assert got["test_oa"] == pytest.approx(expected["test_oa"]) and got["val_oa"] == pytest.approx(expected["val_oa"])
    full_log = (tmp_path / "full" / "log.csv").read_text().splitlines()
    run_log = (run / "log.csv").read_text().splitlines()
    strip = lambda lines: [",".join(x.split(",")[:-1]) for x in lines]  # noqa: E731  (drop the seconds column)
    assert strip(run_log) == strip(full_log)
