"""The config groups vla_policy/, optim/, rollout/ and the settings that follow one another (issue 21):
LoRA follows policy.finetune, every data config's K follows the action head, the evaluation after
training follows the data's benchmark, and the LIBERO LeRobot preset reads LIBERO's keys."""

import json
import logging
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate

from anchoralign.data.episodes import DatasetFormatError

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
BASE = ["paths.output_dir=/tmp/unused", f"paths.root_dir={REPO}"]


def train_cfg(*overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=[*BASE, *overrides])


def eval_cfg(*overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("eval", overrides=list(overrides))


def data_cfg(group, *overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF / "data"), version_base="1.3"):
        return compose(group, overrides=list(overrides))


ROLLOUT = {"episodes": None, "workers": 2, "replan_every": 4, "max_steps": None, "videos_per_cell": 2,
           "seed": None, "progress": True}


def test_train_and_eval_share_the_rollout_group():
    t, e = train_cfg(), eval_cfg("ckpt=x")
    assert {k: t.eval[k] for k in ROLLOUT} == ROLLOUT == {k: e[k] for k in ROLLOUT}
    assert t.eval.benchmark == "tabletop" and e.benchmark.name == "tabletop"
    # the command lines keep their spelling
    assert train_cfg("eval.episodes=20", "eval.workers=1").eval.episodes == 20
    e = eval_cfg("ckpt=x", "episodes=5", "workers=3", "replan_every=4")
    assert (e.episodes, e.workers, e.replan_every) == (5, 3, 4)
    c = train_cfg("optim.lr=1e-3", "policy.raw_features=vision_text")
    assert c.optim.lr == 1e-3 and c.policy.raw_features == "vision_text"
    assert set(c.policy) == {"num_action_queries", "finetune", "raw_features", "use_proprio", "locator"}  # VLAPolicy's kwargs


@pytest.mark.parametrize("backbone", ["tiny_vlm", "prismatic_qwen25_0_5b", "qwen25_vl_3b", "qwen25_0_5b_shape"])
@pytest.mark.parametrize("finetune,enabled", [("lora", True), ("full", False), ("frozen", False)])
def test_lora_follows_policy_finetune(backbone, finetune, enabled):
    assert train_cfg(f"backbone={backbone}", f"policy.finetune={finetune}").backbone.lora.enabled is enabled


def test_frozen_experiment_needs_no_lora_override():
    c = train_cfg("+experiment=frozen_backbone")
    assert c.policy.finetune == "frozen" and c.backbone.lora.enabled is False


@pytest.mark.parametrize("group", ["tabletop", "lerobot", "lerobot_libero", "rlds_libero"])
def test_every_data_config_takes_k_from_the_action_head(group):
    c = train_cfg(f"data={group}", "data.root=/x", "action_head.chunk_size=4")
    assert c.data.chunk_size == 4 == c.action_head.chunk_size


@pytest.mark.parametrize("group,benchmark", [("tabletop", "tabletop"), ("lerobot", None), ("lerobot_libero", "libero"),
                                             ("rlds_libero", "libero")])
def test_the_evaluation_follows_the_datas_benchmark(group, benchmark):
    c = train_cfg(f"data={group}", "data.root=/x")
    assert c.data.benchmark == benchmark and c.eval.benchmark == benchmark
    assert train_cfg(f"data={group}", "data.root=/x", "eval.benchmark=tabletop_plus").eval.benchmark == "tabletop_plus"


def test_evaluator_is_built_and_checked_before_training():
    from anchoralign.evaluation.after_training import EvaluateAfterTraining
    from anchoralign.training.train_policy import build_evaluator

    ev = build_evaluator(train_cfg("eval.episodes=3"))
    assert isinstance(ev, EvaluateAfterTraining) and ev.benchmark == "tabletop" and ev.episodes == 3 and ev.workers == 2
    assert build_evaluator(train_cfg("eval_at_end=false")) is None
    with pytest.raises(ValueError, match="unknown benchmark 'nope'.*eval_at_end=false"):
        build_evaluator(train_cfg("eval.benchmark=nope"))


def test_libero_evaluation_without_libero_fails_before_training():
    try:
        import libero.libero  # noqa: F401

        pytest.skip("LIBERO is installed here")
    except Exception:
        pass
    from anchoralign.training.train_policy import build_evaluator

    with pytest.raises(ValueError, match="libero.*Install it.*eval_at_end=false"):
        build_evaluator(train_cfg("data=rlds_libero", "data.root=/x"))


def _libero_named_dataset(root: Path) -> Path:
    """A tiny LeRobot set with LIBERO's feature names and gripper (-1 open, +1 close)."""
    from anchoralign.data.lerobot.writer import LeRobotWriter
    from anchoralign.testing.lerobot import synthetic_episodes

    eps = synthetic_episodes(3, image_size=16, lengths=(10, 12), cameras=("image", "wrist_image"))
    with LeRobotWriter(root, {k: (16, 16) for k in eps[0].images}, codec="h264") as w:
        for ep in eps:
            a = ep.actions.copy()
            a[:, -1] = 2 * a[:, -1] - 1
            w.add_episode(ep.task, ep.states, a, ep.images)
    return root


@pytest.fixture(scope="module")
def libero_named(tmp_path_factory):
    return _libero_named_dataset(tmp_path_factory.mktemp("libero_named") / "ds")


def test_lerobot_libero_preset_reads_liberos_keys(libero_named):
    cfg = data_cfg("lerobot_libero", f"root={libero_named}", "num_workers=0", "val_num_workers=0", "seed=0",
                   "batch_size=4", "image_size=16")
    dm = instantiate(cfg)
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    assert b.images.shape[1:] == (2, 3, 16, 16) and b.actions.shape[1:] == (8, 7)
    assert set(b.actions[..., 6][~b.action_is_pad].tolist()) <= {0.0, 1.0}  # LIBERO's -1/+1 mapped to ours
    assert dm.benchmark == "libero"


def test_the_camera_error_names_the_real_key(libero_named):
    cfg = data_cfg("lerobot", f"root={libero_named}", "num_workers=0", "val_num_workers=0", "seed=0")
    dm = instantiate(cfg)
    with pytest.raises(DatasetFormatError, match=r"data\.source\.cameras\.<camera>.*data=lerobot_libero") as e:
        dm.setup("fit")
    assert "observation.images.image" in str(e.value)


def test_training_on_data_of_no_benchmark_skips_the_evaluation(libero_named, tmp_path, caplog):
    from anchoralign.training.run import main as run_main

    cfg = train_cfg("data=lerobot_libero", f"data.root={libero_named}", "data.benchmark=null", "data.batch_size=4",
                    "data.num_workers=0", "data.val_num_workers=0", "data.image_size=16", "backbone.pretrained=false",
                    "trainer.max_steps=1", "policy.num_action_queries=8", f"paths.output_dir={tmp_path}",
                    "callbacks.vqa_retention=null", "callbacks.head_warmup.steps=0", "logger=none", "num_threads=1")
    assert cfg.eval_at_end is True and cfg.eval.benchmark is None
    with caplog.at_level(logging.INFO, logger="anchoralign.training.train_policy"):
        m = run_main(cfg)
    assert "eval" not in m and "eval" not in m["time_s"]
    assert "eval" not in json.loads((tmp_path / "metrics.json").read_text())
    assert any("no evaluation after training" in r.getMessage() for r in caplog.records)
    assert m["global_step"] == 1
