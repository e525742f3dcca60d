"""Shared test setup: offscreen MuJoCo on the CPU, few threads, repo paths."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)  # 2 threads on 2 shared cores spin at barriers: measured 10-100x slower under load

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = REPO_ROOT / "conf"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def conf_dir() -> Path:
    return CONF_DIR


# pytest config's `timeout` (600 s) is the default tier's cap on one test; the slow and SLURM tiers
# run minutes-long jobs (training runs, 60-episode rollouts, a cluster start-up), so their tests get an
# hour unless they carry their own @pytest.mark.timeout.
LONG_TIER_TIMEOUT_S = 3600


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("timeout") is None and (item.get_closest_marker("slow") or item.get_closest_marker("slurm")):
            item.add_marker(pytest.mark.timeout(LONG_TIER_TIMEOUT_S))
