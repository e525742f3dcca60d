"""Hold files: a job or a warm-up that a live process on this machine holds is left to it; stale holds are taken."""

import json
import socket
import subprocess
import sys

import pytest
from test_train import composed, dataset, small  # noqa: F401  (dataset: the synthetic LeRobot fixture)

from anchoralign import holds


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


def test_demos_another_process_is_collecting_are_waited_for_not_collected_twice(dataset, tmp_path, other_process,
                                                                               monkeypatch):
    """Two copies of a grid command started together on a fresh clone: one collects the demos, the other waits
    for them; a dead collector's hold is taken over and the demos collected once."""
    import shutil
    import threading

    from hydra.utils import instantiate

    import anchoralign.data.collect as collect
    from anchoralign.data import datamodule

    calls = []

    def fake_collect(out, **kwargs):
        calls.append(out)
        shutil.copytree(dataset, out)

    monkeypatch.setattr(collect, "collect_demos", fake_collect)
    monkeypatch.setattr(datamodule, "COLLECT_POLL_S", 0.05)

    def module(root):
        dm = instantiate(composed(small(root, tmp_path)).data)
        dm.collect_kwargs = {"n_episodes": 3}  # as data.collect gives it: collect when the folder is empty
        return dm

    root = tmp_path / "data" / "tabletop"
    lock = root.parent / f".{root.name}.collecting"
    lock.parent.mkdir(parents=True)
    lock.write_text(json.dumps(_hold_of(other_process)))
    threading.Timer(0.3, lambda: shutil.copytree(dataset, root)).start()  # the other copy finishes
    module(root).prepare_data()
    assert calls == [] and (root / "meta" / "info.json").is_file() and lock.exists()  # its hold, left alone
    other_process.kill()
    other_process.wait()
    fresh = tmp_path / "data" / "other"
    stale = fresh.parent / f".{fresh.name}.collecting"
    stale.write_text(lock.read_text())  # a hold of the dead process
    module(fresh).prepare_data()
    assert calls == [fresh] and (fresh / "meta" / "info.json").is_file() and not stale.exists()
    module(fresh).prepare_data()  # collected: nothing to do
    assert calls == [fresh]
