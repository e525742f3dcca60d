"""Hold files: a job or a warm-up that a live process on this machine holds is left to it; stale holds are taken."""

import json
import socket
import subprocess
import sys

import pytest
from test_train import composed, dataset, small  # noqa: F401  (dataset: the synthetic LeRobot fixture)

from anchoralign.training import holds


@pytest.fixture
def other_process():
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield p
    p.kill()
    p.wait()


def _hold_of(proc, host=None, start="auto"):
    return {"host": host or socket.gethostname(), "pid": proc.pid,
            "start": holds._start_ticks(proc.pid) if start == "auto" else start, "since": "then"}


def test_a_free_hold_is_taken_kept_and_released(tmp_path):
    path = tmp_path / "job" / ".running"
    assert holds.acquire(path) is None and holds.read(path)["pid"] == holds.me()["pid"]
    assert holds.acquire(path) is None  # this process holds it already
    holds.release(path)
    assert not path.exists()


def test_a_live_holder_keeps_it_and_a_dead_one_does_not(tmp_path, other_process):
    path = tmp_path / ".running"
    path.write_text(json.dumps(_hold_of(other_process)))
    rec = holds.acquire(path)
    assert rec is not None and rec["pid"] == other_process.pid
    holds.release(path)  # not this process's: left alone
    assert path.exists()
    other_process.kill()
    other_process.wait()
    assert holds.acquire(path) is None and holds.read(path)["pid"] == holds.me()["pid"]


@pytest.mark.parametrize("field", ["host", "start"])
def test_another_host_or_a_reused_pid_is_stale(tmp_path, other_process, field):
    path = tmp_path / ".running"
    rec = _hold_of(other_process, host="elsewhere") if field == "host" else _hold_of(other_process, start="1")
    path.write_text(json.dumps(rec))
    assert holds.acquire(path) is None


def test_a_grid_job_held_by_another_process_is_skipped_before_any_compute(dataset, tmp_path, other_process):

    from anchoralign.training.run import main as run_main
    from anchoralign.training.train_policy import HOLD_FILE

    out = tmp_path / "run"
    out.mkdir()
    (out / HOLD_FILE).write_text(json.dumps(_hold_of(other_process)))
    m = run_main(composed(small(dataset, out, ["+skip_if_done=true"])))
    assert m["held_by"]["pid"] == other_process.pid and not (out / "checkpoints").exists()
    other_process.kill()
    other_process.wait()
    m = run_main(composed(small(dataset, out, ["+skip_if_done=true"])))  # the holder died: this process runs it
    assert m["global_step"] == 3 and not (out / HOLD_FILE).exists()
