#!/usr/bin/env bash
# Non-editable install check: the package works from a wheel, away from the repository.
#
#   .ci/check_install.sh            # installs the committed tree (git archive HEAD)
#   SRC=. .ci/check_install.sh      # installs the working tree as it is
#
# 1. a fresh venv gets `pip install <src>` (non-editable; torch==2.13.0 comes from PIP_FIND_LINKS
#    where a machine has local wheels);
# 2. from a temporary directory outside the repository it builds a tiny policy on the shipped tiny
#    VLM (package data), exports it, loads the export, serves it over the websocket server and
#    evaluates it through that server (and in process) for two short tabletop episodes with the
#    config tree the wheel carries;
# 3. `git grep "parents["` under src/ finds no path derived from a module's own file (a path into
#    the repository, which a wheel does not have).
# Prints the time of each step. Needs network access to the package index (or a warm pip cache).
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python3}"
WORK="$(mktemp -d -t anchoralign-install-XXXXXX)"
trap 'rm -rf "$WORK"' EXIT
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
t0=$SECONDS
step() { echo "[check_install] $(( SECONDS - t0 ))s: $*"; }

step "3. no path into the repository under src/"
bad="$(git -C "$REPO" grep -n "parents\[" -- src/ | grep -E "Path\(__file__\)|\(__file__\)\.resolve\(\)" || true)"
if [ -n "$bad" ]; then
  echo "paths derived from a module's own file (they point into the repository, which a wheel lacks):"
  echo "$bad"
  exit 1
fi

if [ -n "${SRC:-}" ]; then
  src="$(cd "$SRC" && pwd)"
else
  src="$WORK/src"
  mkdir -p "$src"
  git -C "$REPO" archive HEAD | tar -x -C "$src"
fi
step "1. fresh venv, pip install $src (non-editable)"
"$PY" -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install -q --upgrade pip
t_install=$SECONDS
"$WORK/venv/bin/python" -m pip install -q "$src"
step "   installed in $(( SECONDS - t_install ))s"

step "2. export, serve, evaluate from $WORK/run"
mkdir -p "$WORK/run"
cd "$WORK/run"
"$WORK/venv/bin/python" - <<'PY'
import json
import time
from pathlib import Path

import anchoralign
from anchoralign.paths import conf_dir

pkg = Path(anchoralign.__file__).resolve().parent
assert "site-packages" in pkg.parts, f"anchoralign imports from {pkg}, not from the installed wheel"
assert (conf_dir() / "eval.yaml").is_file() and (pkg / "assets" / "tiny_vlm" / "config.json").is_file(), pkg

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

from anchoralign.data.normalize import NormStats
from anchoralign.evaluation.run import main as evaluate
from anchoralign.models.policy import build_policy
from anchoralign.models.rollout import load_rollout_policy
from anchoralign.serving.server import PolicyServer, ServerConfig
from anchoralign.training.export import export_policy

t = time.perf_counter()
cfg = {"backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": True,
                    "lora": {"enabled": True, "r": 4, "alpha": 8}},
       "action_head": {"_target_": "anchoralign.models.heads.BridgeAttentionHead", "_partial_": True,
                       "chunk_size": 8, "num_heads": 4},
       "policy": {"num_action_queries": 8, "finetune": "lora"}}
torch.manual_seed(0)
policy = build_policy(OmegaConf.create(cfg)).eval()
stats = NormStats(action_q01=[-0.5] * 6 + [0], action_q99=[0.5] * 6 + [1], proprio_q01=[-1] * 8, proprio_q99=[1] * 8)
image_size = int(json.loads((pkg / "assets" / "tiny_vlm" / "config.json").read_text()).get("image_size", 128))
export = export_policy(policy, Path("export"), cfg, stats, {"cameras": ["front", "wrist"], "image_size": image_size,
                                                             "crop_area": 0.9})
print(f"exported {export} in {time.perf_counter() - t:.1f}s")

def run_eval(name, target):
    # workers=1: this script comes from stdin, which spawned rollout workers cannot re-import
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        ecfg = compose(config_name="eval", overrides=["progress=false", "benchmark=tabletop", "episodes=2", "max_steps=24", "workers=1",
                                                       "videos_per_cell=0", "tensorboard=false", target])
    with open_dict(ecfg):
        ecfg.out_dir = str(Path(name).resolve())
    evaluate(ecfg)
    rows = [json.loads(line) for line in (Path(name) / "eval" / "tabletop" / "episodes.jsonl").open()]
    assert len(rows) == 2 and not any(r.get("error") for r in rows), rows
    return [(r["seed"], r["success"], r["steps"]) for r in rows]

t = time.perf_counter()
server = PolicyServer(load_rollout_policy(str(export)), ServerConfig(port=0))
with server.running() as url:
    served = run_eval("served", f"policy={url}")
local = run_eval("local", f"ckpt={export}")
assert served == local, (served, local)
print(f"served and in-process evaluation agree ({served}) in {time.perf_counter() - t:.1f}s")
PY
step "done"
