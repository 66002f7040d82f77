"""One writer per run directory: a second `train` on a directory that a live process writes is
refused at once in one line naming the directory and the process; a writer that dies (even by
SIGKILL) releases the lock; readers (`evaluate`, `plot`) need no lock."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mqncqr.cli import main
from mqncqr.train import LOCK_FILE, RunDirBusy, RunDirLock

FLAGS = ["--algo", "bc", "--dataset", "two-paths", "--dataset-size", "300", "--steps", "20",
         "--scan-steps", "10", "--eval-every", "0", "--final-episodes", "5", "--no-progress",
         "--actor-hidden", "16", "--batch-size", "32"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("lock") / "run"
    assert main(["train", *FLAGS, "--out", str(out)]) == 0
    return out


def _holder(out):
    """A process that takes the run directory's lock and sleeps until killed."""
    code = ("import sys, time; from mqncqr.train import RunDirLock; "
            "lock = RunDirLock(sys.argv[1]).__enter__(); print('held', flush=True); "
            "time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_while_a_live_process_holds_the_run(finished, capsys):
    summary = (finished / "summary.json").read_bytes()
    holder = _holder(finished)
    try:
        capsys.readouterr()
        code = main(["train", "--resume", "--out", str(finished), "--steps", "40"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1
        assert f"{finished} is being written by process {holder.pid}" in err
        assert (finished / "summary.json").read_bytes() == summary  # untouched
        # readers need no lock
        assert main(["evaluate", str(finished), "--episodes", "3"]) == 0
        assert json.loads(capsys.readouterr().out)["episodes"] == 3
        assert main(["plot", str(finished), "--out", str(finished.parent / "fig")]) == 0
    finally:
        holder.kill()
        holder.wait()


def test_a_killed_writer_releases_the_lock(tmp_path):
    out = tmp_path / "run"
    holder = _holder(out)
    with pytest.raises(RunDirBusy, match=str(holder.pid)):
        RunDirLock(out).__enter__()
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    deadline = time.monotonic() + 10
    while True:  # the kernel drops the lock with the process
        try:
            with RunDirLock(out):
                break
        except RunDirBusy:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    assert (out / LOCK_FILE).is_file()


def test_a_new_run_may_start_in_a_directory_holding_only_a_released_lock(tmp_path, capsys):
    out = tmp_path / "run"
    with RunDirLock(out):
        pass
    assert main(["train", *FLAGS, "--out", str(out)]) == 0
    assert (out / "summary.json").is_file()
