"""Resume: which checkpoint a run starts from, and a SIGKILLed run that resumes ends as an uninterrupted one."""

from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from _runs import (EXACT_RESUME, PY, REPO, STANDIN, env, kill_after, metrics, run, tiny_dataset,  # noqa: F401
                   tiny_train_args)
from anchoralign.training.resume import epoch_seed, latest_checkpoint, resolve_ckpt_path


def _ckpt(path: Path, mtime: float | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"step": path.stem}, path)
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return path


def _cfg(out: Path, **kw) -> OmegaConf:
    return OmegaConf.create({"ckpt_path": None, "auto_resume": True, "paths": {"output_dir": str(out)}, **kw})


def test_fresh_run_starts_from_scratch(tmp_path: Path) -> None:
    assert resolve_ckpt_path(_cfg(tmp_path / "run")) is None


def test_run_dir_with_last_ckpt_auto_resumes(tmp_path: Path) -> None:
    last = _ckpt(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert resolve_ckpt_path(_cfg(tmp_path / "run")) == str(last)
    assert resolve_ckpt_path(_cfg(tmp_path / "run", auto_resume=False)) is None


def test_truncated_last_falls_back_to_newest_complete(tmp_path: Path) -> None:
    d = tmp_path / "run" / "checkpoints"
    _ckpt(d / "step_000002.ckpt", time.time() - 20)
    newest = _ckpt(d / "step_000004.ckpt", time.time() - 10)
    (d / "last.ckpt").write_bytes(newest.read_bytes()[:100])  # killed mid-write
    with pytest.warns(UserWarning, match="incomplete"):
        assert resolve_ckpt_path(_cfg(tmp_path / "run")) == str(newest)


def test_ckpt_path_last_continues_the_newest_sibling_run(tmp_path: Path) -> None:
    runs = tmp_path / "outputs" / "policy" / "runs"
    _ckpt(runs / "2026-01-01_10-00-00" / "checkpoints" / "last.ckpt", time.time() - 100)
    newer = _ckpt(runs / "2026-01-01_11-00-00" / "checkpoints" / "last.ckpt", time.time() - 50)
    this = runs / "2026-01-01_12-00-00"
    assert resolve_ckpt_path(_cfg(this, ckpt_path="last")) == str(newer)
    own = _ckpt(this / "checkpoints" / "last.ckpt")
    assert resolve_ckpt_path(_cfg(this, ckpt_path="last")) == str(own)  # its own comes first


def test_bad_requests_fail_with_a_message(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="ckpt_path=last: no checkpoint"):
        resolve_ckpt_path(_cfg(tmp_path / "a" / "run", ckpt_path="last"))
    with pytest.raises(FileNotFoundError, match="no such file"):
        resolve_ckpt_path(_cfg(tmp_path, ckpt_path=str(tmp_path / "missing.ckpt")))
    junk = tmp_path / "junk.ckpt"
    junk.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a complete checkpoint"):
        resolve_ckpt_path(_cfg(tmp_path, ckpt_path=str(junk)))
    assert latest_checkpoint(tmp_path / "nothing") is None


def test_epoch_seed_depends_only_on_seed_and_epoch() -> None:
    seeds = {epoch_seed(s, e) for s in range(5) for e in range(50)}
    assert len(seeds) == 250 and epoch_seed(3, 7) == epoch_seed(3, 7)


def _standin(workers: int) -> list:
    return [STANDIN, f"num_workers={workers}", "steps=14", "every_n_train_steps=3"]


@pytest.fixture(scope="module")
def standin_ref(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """An uninterrupted stand-in run (14 steps, 4 per epoch, 2 loader workers)."""
    d = tmp_path_factory.mktemp("standin") / "ref"
    run([*_standin(2), f"hydra.run.dir={d}"])
    return metrics(d)


def _assert_same(a: dict, b: dict) -> None:
    assert b["global_step"] == a["global_step"] == 14
    assert b["param_sum"] == a["param_sum"] and b["param_abs_sum"] == a["param_abs_sum"]  # bit-identical
    assert b["train/loss"] == pytest.approx(a["train/loss"], rel=1e-6)


@pytest.mark.parametrize("workers", [2, pytest.param(0, marks=pytest.mark.slow)])
def test_sigkill_then_resume_matches_uninterrupted_standin(tmp_path: Path, standin_ref: dict, workers: int) -> None:
    """The stand-in app (a plain shuffled DataLoader whose dataset augments from the global RNG, as
    the real DataModule does) killed after step 6 of 14 (mid-epoch: 4 steps per epoch), then rerun
    in the same directory: auto-resume plus ExactResume give bit-identical weights."""
    if workers == 2:
        ref = standin_ref
    else:
        run([*_standin(workers), f"hydra.run.dir={tmp_path / 'ref'}"])
        ref = metrics(tmp_path / "ref")
    res = tmp_path / "res"
    kill_after([*_standin(workers), f"hydra.run.dir={res}", "sleep_per_step=0.3"], res / "checkpoints" / "step_0006.ckpt")
    assert not (res / "metrics.json").exists()
    out = run([*_standin(workers), f"hydra.run.dir={res}"])
    assert f"RESUME_FROM={res / 'checkpoints' / 'last.ckpt'}" in out.stdout
    _assert_same(ref, metrics(res))


@pytest.mark.subprocess
@pytest.mark.parametrize("stop", [4, pytest.param(5, marks=pytest.mark.slow)])
def test_sigterm_saves_then_resumes_at_the_same_step(tmp_path: Path, standin_ref: dict, stop: int) -> None:
    """Preemption (SIGTERM, as `scontrol requeue` sends) with ModelCheckpoint(save_on_exception=True):
    Lightning stops after the current batch and saves it, so the restart loses no step. Step 4 is
    an epoch's last batch (Lightning's loop state there needs ExactResume's fix), step 5 mid-epoch."""
    res = tmp_path / "res"
    args = [*_standin(2), f"hydra.run.dir={res}", "save_on_exception=true"]
    first = subprocess.run([PY, *map(str, args), f"sigterm_at_step={stop}"], cwd=REPO, env=env(),
                           capture_output=True, text=True, timeout=600)
    saved = re.search(r"saved checkpoint to (\S+)", first.stderr)
    assert saved, first.stderr[-3000:]
    assert Path(saved.group(1)).name == f"step_{stop:04d}.ckpt"  # off the every-3-steps grid
    assert not (res / "metrics.json").exists()
    out = run(args)
    assert "Auto-resume" in out.stderr
    _assert_same(standin_ref, metrics(res))


@pytest.mark.slow
def test_sigkill_after_an_epoch_end_checkpoint_resumes_exactly(tmp_path: Path, standin_ref: dict) -> None:
    res = tmp_path / "res"
    args = [*_standin(2), f"hydra.run.dir={res}", "every_n_train_steps=4"]  # checkpoints close epochs
    kill_after([*args, "sleep_per_step=0.3"], res / "checkpoints" / "step_0008.ckpt")
    run(args)
    _assert_same(standin_ref, metrics(res))


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_train_py(tmp_path: Path, tiny_dataset: Path) -> None:
    """The real train.py (tiny VLM, full objective) killed after step 4 of 8 and restarted with the
    same run directory ends with the same losses and weights as an uninterrupted run."""
    args = ["train.py", *tiny_train_args(tiny_dataset, steps=8, every=2), EXACT_RESUME]
    run([*args, f"hydra.run.dir={tmp_path / 'ref'}"])
    res = tmp_path / "res"
    # held after step 4 (never released) so the kill lands mid-run however fast the machine is
    hold = ["++callbacks.hold._target_=anchoralign.testing.hold.HoldAtStep", "++callbacks.hold.step=4",
            f"++callbacks.hold.until={tmp_path / 'never'}"]
    kill_after([*args, *hold, f"hydra.run.dir={res}"], res / "checkpoints" / "step_000004.ckpt")
    run([*args, f"hydra.run.dir={res}"])
    a, b = metrics(tmp_path / "ref"), metrics(res)
    assert b["global_step"] == a["global_step"] == 8
    for k in ("train/loss", "train/loss_action", "train/loss_anchor", "train/loss_align"):
        assert b["final"][k] == pytest.approx(a["final"][k], rel=1e-5, abs=1e-7), k
    wa = torch.load(tmp_path / "ref" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    wb = torch.load(res / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"]
    assert wa.keys() == wb.keys()
    assert max(float((wa[k].float() - wb[k].float()).abs().max()) for k in wa) < 1e-6


def test_hold_at_step_waits_for_its_file_and_lets_go_on_sigterm(tmp_path: Path) -> None:
    """The hold the kill/requeue tests use: it blocks only at its step, until the file appears,
    lets go when Lightning has seen SIGTERM, and names the file when it gives up."""
    import threading
    import time
    from types import SimpleNamespace

    from anchoralign.testing.hold import HoldAtStep

    release = tmp_path / "release"
    hold = HoldAtStep(step=4, until=str(release), timeout_s=5.0, poll_s=0.01)
    hold.on_train_batch_start(SimpleNamespace(global_step=3, received_sigterm=False), None, None, 0)  # other steps pass
    threading.Timer(0.3, release.touch).start()
    t0 = time.monotonic()
    hold.on_train_batch_start(SimpleNamespace(global_step=4, received_sigterm=False), None, None, 0)
    assert release.exists() and time.monotonic() - t0 >= 0.25
    never = HoldAtStep(step=4, until=str(tmp_path / "never"), timeout_s=0.2, poll_s=0.01)
    never.on_train_batch_start(SimpleNamespace(global_step=4, received_sigterm=True), None, None, 0)  # SIGTERM: go
    with pytest.raises(TimeoutError, match="never"):
        never.on_train_batch_start(SimpleNamespace(global_step=4, received_sigterm=False), None, None, 0)
