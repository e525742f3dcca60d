"""The no-VLM baseline (`+experiment=cnn_baseline`): the FiLM CNN, its export and a train.py run."""

import json

import numpy as np
import pytest
import torch

from anchoralign.models.artefact import CNN_FORMAT, PolicyLoadError, load_policy
from anchoralign.models.cnn_policy import (CNNPolicyConfig, FiLMCNNPolicy, build_vocabulary, instruction_words,
                                           spatial_softmax)
from anchoralign.models.rollout import VLARolloutPolicy, load_rollout_policy
from anchoralign.training.run import ConfigError, main as run_main, validate_config

from test_train import composed, small  # noqa: F401  (the synthetic dataset fixture is test_train's)
from test_train import dataset  # noqa: F401

RED = "pick up the red cube and place it on the plate"
BLUE = "pick up the blue cube and place it on the plate"


def tiny(**kw) -> FiLMCNNPolicy:
    torch.manual_seed(0)
    cfg = dict(chunk_size=4, image_size=32, channels=(16, 32, 32), keypoints=8, width=64,
               vocabulary=build_vocabulary([RED, BLUE]))
    return FiLMCNNPolicy(CNNPolicyConfig(**{**cfg, **kw}))


def test_vocabulary_is_the_training_words_and_unknown_words_share_one_id():
    assert instruction_words("Pick up the RED mug.") == ["pick", "up", "the", "red", "mug"]
    vocab = build_vocabulary([RED, BLUE])
    assert vocab == tuple(sorted(set(RED.split()) | {"blue"}))
    m = tiny()
    torch.nn.init.normal_(m.words.weight)
    pink = m.encode_instructions(["pink"], torch.device("cpu"))
    cyan = m.encode_instructions(["cyan"], torch.device("cpu"))
    torch.testing.assert_close(pink, cyan)  # both <unk>
    torch.testing.assert_close(pink[0], m.words.weight[0])
    assert not torch.allclose(m.encode_instructions(["red"], torch.device("cpu")), pink)


def test_film_starts_unconditioned_and_then_follows_the_instruction():
    m = tiny()
    x, p = torch.rand(1, 2, 3, 32, 32), torch.zeros(1, 8)
    a, b = m(x, [RED], p), m(x, [BLUE], p)
    assert a.shape == (1, 4, 7) and torch.equal(a, b)  # zero-initialised FiLM
    torch.nn.init.normal_(m.words.weight, std=0.5)
    assert float((m(x, [RED], p) - m(x, [BLUE], p)).abs().max().detach()) > 1e-3


def test_spatial_softmax_reads_where_each_map_peaks():
    maps = torch.full((1, 2, 8, 8), -50.0)
    maps[0, 0, 0, 7] = 50.0  # top right: x = +1, y = -1
    maps[0, 1, 7, 0] = 50.0  # bottom left
    torch.testing.assert_close(spatial_softmax(maps), torch.tensor([[[1.0, -1.0], [-1.0, 1.0]]]), atol=1e-4, rtol=0)
    m = tiny()
    assert m.mlp[0].in_features == 2 * 8 * 2 + 8  # cameras x keypoints x (x, y) + proprio
    flat = tiny(pool="flatten")
    assert flat.mlp[0].in_features == 2 * 32 * 4 * 4 + 8  # 32 px after 3 stride-2 blocks: 4x4 maps
    with pytest.raises(ValueError, match="images"):
        m(torch.rand(1, 2, 3, 64, 64), [RED], torch.zeros(1, 8))


@pytest.mark.parametrize("kw,match", [
    (dict(pool="max"), "pool must be one of"),
    (dict(image_size=36), "must be divisible by 2\\^3"),
    (dict(channels=(12, 32, 32)), "divisible by groups=8"),
    (dict(vocabulary=("<unk>",)), "may not contain"),
])
def test_bad_config_is_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        CNNPolicyConfig(**{**dict(image_size=32, channels=(16, 32, 32)), **kw})


def cnn_run(dataset, out, extra=()):
    # the VLA's `small` overrides less those of parts the CNN does not have
    drop = ("backbone.", "policy.", "callbacks.vqa_retention", "callbacks.head_warmup")
    return [o for o in small(dataset, out) if not o.startswith(drop)] + ["+experiment=cnn_baseline", *extra]


def test_train_py_trains_exports_and_reloads_the_cnn(dataset, tmp_path):  # noqa: F811
    cfg = composed(cnn_run(dataset, tmp_path))
    assert validate_config(cfg) == "cnn_policy"
    m = run_main(cfg)
    assert m["global_step"] == 3 and m["experiment"] == ["cnn_baseline"] and m["task"] == "cnn_policy"
    fin = m["final"]
    assert fin["train/loss"] == fin["train/loss_action"] > 0  # L = L_action: no VLM, no other term
    spec = json.loads((tmp_path / "export" / "policy.json").read_text())
    assert spec["format"] == CNN_FORMAT and spec["cnn_policy"]["image_size"] == 64
    assert "red" not in spec["cnn_policy"]["vocabulary"] and "number" in spec["cnn_policy"]["vocabulary"]
    proc = json.loads((tmp_path / "export" / "processor.json").read_text())
    assert proc["crop_area"] == 0.9 and proc["image_size"] == 64 and proc["cameras"] == ["front", "wrist"]
    assert not (tmp_path / "export" / "backbone").exists()

    # the export and last.ckpt give back the same policy, acting the same
    exp, ck = load_policy(tmp_path / "export"), load_policy(tmp_path / "checkpoints" / "last.ckpt")
    assert isinstance(exp.policy, FiLMCNNPolicy) and isinstance(ck.policy, FiLMCNNPolicy)
    x, p = torch.rand(2, 2, 3, 64, 64), torch.zeros(2, 8)
    with torch.no_grad():
        a = exp.policy(x, ["task number 1", "task number 2"], p)
        torch.testing.assert_close(a, ck.policy(x, ["task number 1", "task number 2"], p), atol=0, rtol=0)
    np.testing.assert_array_equal(exp.norm_stats.action_q01, ck.norm_stats.action_q01)

    # it rolls out through the VLA's rollout path: 4 of its 8 actions per query, gripper thresholded
    from anchoralign.sim.tabletop.env import TabletopEnv

    env = TabletopEnv()
    obs = env.reset(seed=0)
    roll = load_rollout_policy(tmp_path / "export", replan_every=4)
    chunk = roll.act_chunk(obs)
    assert chunk.shape == (4, 7) and set(np.unique(chunk[:, -1])) <= {0.0, 1.0}
    assert roll.diagnose(obs) is None  # no language model to ask
    env.close()

    # what reads a VLM says the CNN has none, instead of failing on a missing attribute
    from anchoralign.analysis.loading import load_model
    from anchoralign.evaluation.vqa import load_backbone_for_vqa

    with pytest.raises(ValueError, match="without a VLM"):
        load_model("cnn", str(tmp_path / "export"))
    with pytest.raises(ValueError, match="without a VLM"):
        load_backbone_for_vqa(tmp_path / "export")

    # resumed: 3 more steps from last.ckpt
    m2 = run_main(composed(cnn_run(dataset, tmp_path, ["trainer.max_steps=6"])))
    assert m2["global_step"] == 6


@pytest.mark.parametrize("override,match", [
    ("++callbacks.head_warmup={_target_:anchoralign.training.head_warmup.HeadWarmup}",
     "read a VLM and the CNN baseline has none"),
    ("data.image_size=null", "needs data.image_size"),
    ("data.image_size=60", "must be divisible by 2\\^3"),
    ("cnn_policy.pool=max", "pool must be one of"),
    ("cnn_policy._target_=builtins.dict", "cnn_policy._target_ must be"),
    ("trainer.max_steps=0", "max_steps must be >= 1"),
    ("eval.replan_every=9", "replan_every must be in"),
])
def test_bad_cnn_config_fails_before_training(override, match, dataset, tmp_path):  # noqa: F811
    ov = cnn_run(dataset, tmp_path, ["eval_at_end=true", override])
    with pytest.raises(ConfigError, match=match):
        validate_config(composed(ov))
    assert not (tmp_path / "checkpoints").exists()


def test_a_tampered_cnn_export_is_refused(dataset, tmp_path):  # noqa: F811
    run_main(composed(cnn_run(dataset, tmp_path, ["trainer.max_steps=1"])))
    f = tmp_path / "export" / "policy.json"
    spec = json.loads(f.read_text())
    spec["cnn_policy"]["__import__"] = "os"
    f.write_text(json.dumps(spec))
    with pytest.raises(PolicyLoadError, match="unknown cnn_policy fields"):
        load_policy(tmp_path / "export")
    spec["cnn_policy"].pop("__import__")
    spec["cnn_policy"]["keypoints"] = 16  # weights no longer fit the architecture
    f.write_text(json.dumps(spec))
    with pytest.raises(PolicyLoadError, match="does not match"):
        load_policy(tmp_path / "export")


def test_rollout_policy_reads_the_cnn_dims():
    m = tiny()
    from anchoralign.data.normalize import NormStats

    stats = NormStats(action_q01=np.full(7, -1.0, np.float32), action_q99=np.ones(7, np.float32),
                      proprio_q01=np.full(8, -1.0, np.float32), proprio_q99=np.ones(8, np.float32))
    r = VLARolloutPolicy(m, stats, {"image_size": 32})
    assert r.cameras == ("front", "wrist") and r.action_dim == 7 and r.full_chunk_size == 4
