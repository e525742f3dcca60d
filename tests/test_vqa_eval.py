"""VQA scoring: exact-match per question type, results files in the project's format, ckpt=PATH."""

import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from anchoralign.data.vqa import images_to_tensor
from anchoralign.data.vqa_scoring import VQAExample, normalise_answer, score_examples, score_vqa
from anchoralign.evaluation.vqa import evaluate_backbone, run_vqa_benchmark


class LookupBackbone(torch.nn.Module):
    """Answers from a table keyed by question (a test double for `VLMBackbone.generate`)."""

    def __init__(self, table):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.table = table
        self.calls = []

    def generate(self, images, questions, max_new_tokens=8):
        assert images.dtype == torch.float32 and images.shape[1:] == (2, 3, 8, 8) and float(images.max()) <= 1
        self.calls.append((len(questions), max_new_tokens))
        return [self.table.get(q, "?") for q in questions]


def _ex(q, a, t):
    return VQAExample(torch.zeros(2, 3, 8, 8, dtype=torch.uint8), q, a, t)


def test_normalise_answer():
    assert normalise_answer("  Red. ") == "red"
    assert normalise_answer("a red mug , a pink ball and a cube on the table") == "a red mug, a pink ball and a cube on the table"
    assert normalise_answer("yes") != normalise_answer("no")


def test_images_to_tensor_orders_cameras():
    front = np.full((8, 8, 3), 10, np.uint8)
    wrist = np.full((8, 8, 3), 200, np.uint8)
    t = images_to_tensor({"wrist": wrist, "front": front})
    assert t.shape == (2, 3, 8, 8) and t[0].max() == pytest.approx(10 / 255) and t[1].min() == pytest.approx(200 / 255)
    assert images_to_tensor([front, wrist], as_float=False).dtype == torch.uint8
    with pytest.raises(ValueError, match="lack camera"):
        images_to_tensor({"front": front})


def test_per_type_accuracy_and_batching():
    ex = [_ex("q1", "red", "colour"), _ex("q2", "blue", "colour"), _ex("q3", "two", "count"),
          _ex("q4", "a red mug on the table", "caption")]
    bb = LookupBackbone({"q1": "red", "q2": "green", "q3": "Two.", "q4": "a red mug on the table"})
    s = score_examples(bb, ex, split="heldout", batch_size=8, progress=False)
    assert s.per_type == {"caption": (1.0, 1), "colour": (0.5, 2), "count": (1.0, 1)}
    assert s.accuracy == pytest.approx(0.75) and s.n == 4
    assert (1, 48) in bb.calls and (2, 6) in bb.calls  # captions get a longer budget, in their own batch
    assert s.examples[0]["prediction"] == "green"
    with pytest.raises(ValueError, match="no questions"):
        score_examples(bb, [], split="x", progress=False)


def test_results_files(tmp_path):
    ex = [_ex("q1", "red", "colour"), _ex("q3", "two", "count"), _ex("q5", "yes", "exist")]
    bb = LookupBackbone({"q1": "red", "q3": "three", "q5": "yes"})
    res = evaluate_backbone(bb, ex, tmp_path / "eval" / "vqa", split="heldout", checkpoint="stub")
    d = json.loads((tmp_path / "eval" / "vqa" / "results.json").read_text())
    assert d["benchmark"] == "vqa" and d["summary"]["accuracy"] == pytest.approx(2 / 3)
    cells = {c["axis"]: c for c in d["cells"]}
    assert set(cells) == {"colour", "count", "exist"}
    assert all(c["suite"] == "vqa" and c["level"] == 0 and c["episodes"] == 1 for c in cells.values())
    assert cells["count"]["success_rate"] == 0.0 and cells["colour"]["success_rate"] == 1.0
    assert (tmp_path / "eval" / "vqa" / "results.md").read_text().startswith("# vqa")
    assert res.summary["per_type"]["exist"] == 1.0
    assert res.summary["accuracy_without_caption"] == pytest.approx(2 / 3)


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory):
    from anchoralign.data.vqa import collect_vqa

    out = tmp_path_factory.mktemp("vqa") / "corpus"
    collect_vqa(6, out, seed=3, heldout_fraction=0.5, progress=False)
    return out


@pytest.mark.mujoco
def test_score_a_real_backbone_folder_on_a_corpus(small_corpus, tmp_path):
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    bb = build_tiny_vlm(seed=0)
    bb.save_pretrained(tmp_path / "bb")
    s = score_vqa(bb.eval(), small_corpus, "heldout", progress=False)
    assert s.n > 20 and 0.0 <= s.accuracy <= 1.0 and set(s.per_type) >= {"colour", "count", "caption"}
    cfg = OmegaConf.create({"ckpt": str(tmp_path / "bb"), "out_dir": str(tmp_path / "run"), "seed": 0,
                            "benchmark": {"name": "vqa", "corpus_dir": str(small_corpus), "split": "heldout",
                                          "batch_size": 32, "max_items": 16}})
    out = run_vqa_benchmark(cfg)
    d = json.loads((tmp_path / "run" / "eval" / "vqa" / "results.json").read_text())
    assert sum(c["episodes"] for c in d["cells"]) == 16 and d["checkpoint"] == str(tmp_path / "bb")
    assert out["accuracy"] == d["summary"]["accuracy"]


def test_bad_ckpt_and_corpus(tmp_path):
    from anchoralign.evaluation.vqa import load_backbone_for_vqa

    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_backbone_for_vqa(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a backbone folder"):
        load_backbone_for_vqa(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="collect.py kind=vqa"):
        score_vqa(LookupBackbone({}), tmp_path / "no-corpus", "heldout")


def test_heldout_attribute_groups():
    ex = [_ex("what colour is the ball ?", "pink", "colour"), _ex("is there a cyan mug ?", "no", "exist"),
          _ex("how many balls are there ?", "two", "count"), _ex("what colour is the mug ?", "red", "colour")]
    bb = LookupBackbone({"what colour is the ball ?": "pink", "is there a cyan mug ?": "yes",
                         "how many balls are there ?": "two", "what colour is the mug ?": "red"})
    s = score_examples(bb, ex, progress=False)
    assert s.per_group == {"heldout_colour": (0.5, 2), "heldout_shape": (1.0, 2)}
    from anchoralign.evaluation.vqa import vqa_results

    summary = vqa_results(s, checkpoint="stub").summary
    assert summary["per_group"]["heldout_colour"] == {"accuracy": 0.5, "questions": 2}
    assert summary["accuracy"] == pytest.approx(0.75)


def test_pretraining_writes_its_score_through_the_configured_writer(conf_dir, tmp_path):
    """`+experiment=pretrain_vlm` names evaluation's writer (pretraining imports nothing above training):
    the final score lands in <run>/eval/vqa as eval.py benchmark=vqa writes it, and metrics.json's
    caption-free accuracy is the score's own."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["+experiment=pretrain_vlm"])
    ex = [_ex("what colour is the ball ?", "pink", "colour"), _ex("describe the scene .", "a red mug .", "caption")]
    s = score_examples(LookupBackbone({"what colour is the ball ?": "pink"}), ex, progress=False)
    instantiate(cfg.pretrain.results)(s, tmp_path / "eval" / "vqa", checkpoint="run/export/backbone", wall_s=1.0)
    d = json.loads((tmp_path / "eval" / "vqa" / "results.json").read_text())
    assert d["benchmark"] == "vqa" and d["checkpoint"] == "run/export/backbone"
    assert d["summary"]["accuracy"] == pytest.approx(0.5)
    assert d["summary"]["accuracy_without_caption"] == s.accuracy_without("caption") == pytest.approx(1.0)
    assert (tmp_path / "eval" / "vqa" / "results.md").read_text().startswith("# vqa")
