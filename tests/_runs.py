"""Helpers for tests that run the CLIs as subprocesses (train.py, the stand-in app, SLURM)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import pytest

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
STANDIN = REPO / "tests" / "fixtures" / "standin" / "app.py"
EXACT_RESUME = "++callbacks.exact_resume._target_=anchoralign.training.resume.ExactResume"


# Set in the pytest process by libraries that earlier in-process tests imported or ran (cv2 points
# LD_LIBRARY_PATH into its wheel, Lightning exports its seed); a CLI subprocess must start clean.
_LEAKED = ("LD_LIBRARY_PATH", "PL_GLOBAL_SEED", "PL_SEED_WORKERS", "QT_QPA_PLATFORM_PLUGIN_PATH", "QT_QPA_FONTDIR",
           "PYTEST_CURRENT_TEST")


def env() -> dict[str, str]:
    e = {k: v for k, v in os.environ.items() if k not in _LEAKED}
    e.update(MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", TOKENIZERS_PARALLELISM="false",
             HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", HYDRA_FULL_ERROR="1")
    return e


def tiny_train_args(data_root: Path, steps: int = 6, every: int = 2) -> list[str]:
    """Overrides that make train.py a seconds-long run on a small synthetic dataset."""
    return [
        f"data.root={data_root}", "data.collect=null", "data.batch_size=2", "data.num_workers=0",
        "data.val_num_workers=0", "backbone.pretrained=false", "logger=none", "eval_at_end=false",
        "callbacks.progress_bar=null", "callbacks.vqa_retention=null", "callbacks.head_warmup.steps=0", f"trainer.max_steps={steps}", "trainer.limit_val_batches=0",
        f"callbacks.model_checkpoint.every_n_train_steps={every}", "num_threads=1",
        # Seeds must reach data order and the random-init backbone, or a multi-seed sweep repeats one run
        # (data.seed defaults to 0; build_tiny_vlm seeds the global RNG with backbone.seed).
        "data.seed=${seed}", "++backbone.seed=${seed}",
    ]


def run(args: Sequence[str], timeout: float = 600, cwd: Path = REPO) -> subprocess.CompletedProcess:
    r = subprocess.run([PY, *map(str, args)], cwd=cwd, env=env(), capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-5000:]}")
    return r


def wait_for(pred: Callable[[], bool], timeout: float, what: str, poll: float = 0.05) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


def kill_after(args: Sequence[str], marker: Path, timeout: float = 600, cwd: Path = REPO) -> None:
    """Start the command, SIGKILL it as soon as `marker` exists (a periodic checkpoint)."""
    p = subprocess.Popen([PY, *map(str, args)], cwd=cwd, env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: marker.exists() or p.poll() is not None, timeout, f"{marker}")
        if p.poll() is not None:
            raise AssertionError(f"the run ended before {marker.name} appeared:\n{p.stderr.read().decode()[-3000:]}")
        p.send_signal(signal.SIGKILL)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()


def metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic LeRobot dataset (4 episodes, 64x64) that train.py reads with data.root=."""
    from anchoralign.testing.lerobot import write_synthetic_dataset

    root = tmp_path_factory.mktemp("tiny_lerobot") / "ds"
    write_synthetic_dataset(root, n_episodes=4, image_size=64, lengths=(16, 20), seed=2)
    return root
