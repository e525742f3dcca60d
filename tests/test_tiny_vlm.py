"""The shipped tiny VLM: loads from the package assets, has the documented size, answers VQA."""

import json
import math

import pytest
import torch

from anchoralign.models.backbones.factory import tiny_vlm
from anchoralign.models.backbones.tiny import load_tiny_vlm, tiny_vlm_asset_dir


@pytest.fixture(scope="module")
def shipped():
    return load_tiny_vlm().eval()


def test_asset_is_self_contained_and_small():
    d = tiny_vlm_asset_dir()
    for f in ("config.json", "model.safetensors", "tokenizer/tokenizer.json"):
        assert (d / f).exists(), f
    size = sum(p.stat().st_size for p in d.rglob("*") if p.is_file())
    assert size < 8 * 2**20
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["family"] == "prismatic" and cfg["num_cameras"] == 2 and cfg["image_size"] == 128
    assert cfg["conv_stem"] == [16, 32, 64] and cfg["coord_channels"]  # conf/experiment/pretrain_vlm.yaml's towers


def test_tiny_sizes(shipped):
    assert shipped.hidden_size == 128 and shipped.num_layers == 4 and shipped.num_vision_tokens == 128
    llm = shipped.language_model.config
    assert llm.num_attention_heads == 4 and llm.num_key_value_heads == 2  # GQA
    assert shipped.vision_backbone.featurizer.config.num_hidden_layers == 2
    for w in ("forward", "backward", "left", "right", "up", "down", "purple", "seven", "today", "music", "tree", "math"):
        shipped.token_id(w)


@pytest.mark.mujoco
def test_shipped_weights_are_pretrained(shipped, tmp_path):
    """The pretraining record travels with the weights; the shipped model answers the corpus's word facts."""
    from anchoralign.data.vqa import VQACorpus, collect_vqa
    from anchoralign.data.vqa import images_to_tensor

    rec = json.loads((tiny_vlm_asset_dir() / "pretrain_metrics.json").read_text())
    assert rec["steps"] > 0 and 0.0 <= rec["accuracy"] <= 1.0 and rec["per_type"]["colour"] > 0.95
    # language-only facts (qtype "word") need no perception, but the images are the world's renders:
    # pure noise is far outside what the model saw and derails its end-of-answer token
    collect_vqa(6, tmp_path / "vqa", seed=5, image_size=128, heldout_fraction=0.5, progress=False)
    corpus = VQACorpus(tmp_path / "vqa", "all")
    imgs = images_to_tensor(corpus[0].images).unsqueeze(0)
    questions = ["what number comes after three ?", "what grows in a forest ?", "what does a piano play ?"]
    assert shipped.generate(imgs.expand(3, -1, -1, -1, -1), questions) == ["four", "tree", "music"]
    # perception: the colour and shape questions of six scenes it never saw (99 % of each type held out)
    seen = [item for item in corpus if item.qtype in ("colour", "shape")]
    answers = [shipped.generate(images_to_tensor(it.images).unsqueeze(0), [it.question])[0] for it in seen]
    assert len(seen) >= 12 and sum(a == it.answer for a, it in zip(answers, seen)) >= len(seen) - 1


def test_factory_builds_the_default_backbone():
    bb = tiny_vlm(lora={"enabled": True, "r": 8, "alpha": 16, "dropout": 0.0})
    trainable = [n for n, p in bb.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert not bb.lm_head.weight.requires_grad
    with pytest.raises(ValueError, match="unknown lora option"):
        tiny_vlm(lora={"enabled": True, "rank": 8})
    with pytest.raises(FileNotFoundError, match="no pretrained tiny VLM"):
        tiny_vlm(path="/nonexistent/tiny")


def test_hydra_backbone_configs_instantiate(conf_dir):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(conf_dir / "backbone" / "tiny_vlm.yaml")
    bb = instantiate(cfg)
    assert bb.lora_settings.r == 8 and bb.lora_settings.alpha == 16
    for name, r, alpha in (("prismatic_qwen25_0_5b", 64, 128), ("qwen25_vl_3b", 64, 128)):
        c = OmegaConf.load(conf_dir / "backbone" / f"{name}.yaml")
        assert c.lora.r == r and c.lora.alpha == alpha and c._target_.startswith("anchoralign.models.backbones.factory.")


def test_pretraining_scales_the_whole_vision_side_lr():
    """Towers *and* projector train at lr x vision_lr_scale (at full lr the projector washes the image out)."""
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.training.pretrain_vlm import VLMPretrainModule

    bb = build_tiny_vlm(seed=0)
    opt = VLMPretrainModule(bb, lr=1e-3, vision_lr_scale=0.1, warmup_steps=1).configure_optimizers()["optimizer"]
    lr_of = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}  # step 0, after the 1-step warmup
    assert len(lr_of) == sum(1 for _ in bb.parameters())
    for name, p in bb.named_parameters():
        vision = name.startswith(("vision_backbone.", "projector."))
        assert lr_of[id(p)] == pytest.approx(1e-4 if vision else 1e-3), name
    with pytest.raises(ValueError, match="vision_lr_scale must be > 0"):
        VLMPretrainModule(bb, vision_lr_scale=0.0)


@pytest.mark.mujoco
def test_dense_patch_loss_reaches_only_the_vision_side_and_learns(tmp_path):
    """pretrain.patch_loss_weight: per-patch colour/kind read-outs of the projected patches."""
    from anchoralign.data.vqa import VQACorpus, collect_vqa
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.training.pretrain_vlm import SceneQADataset, VLMPretrainModule

    collect_vqa(n_scenes=3, out=tmp_path / "c", seed=0, image_size=32, heldout_fraction=0.0, progress=False)
    ds = SceneQADataset(VQACorpus(tmp_path / "c", "all"), patch_grid=8)
    batch = ds.collate([0, 1, 2])
    assert batch["patch_kind"].shape == batch["patch_colour"].shape == (3, 2 * 64)
    assert batch["patch_geometry"].shape == (3, 2 * 64, 4) and batch["object_weights"].shape == (3, 2, 8, 64)
    seen = batch["object_shape"] >= 0  # each visible object's pooling weights sum to one over its camera's patches
    assert seen.any() and torch.allclose(batch["object_weights"][seen].sum(-1), torch.ones(int(seen.sum())))
    assert 0 < (batch["patch_kind"] > 0).float().mean() < 0.5  # objects, plate, gripper: a minority of patches
    torch.manual_seed(0)
    m = VLMPretrainModule(build_tiny_vlm(seed=0), lr=3e-3, patch_loss_weight=1.0)
    _, terms = m._losses(batch, "question")
    assert set(terms) == {"colour", "kind", "geometry", "object_shape", "object_colour"}
    terms["kind"][0].backward()
    grads = {n: p.grad for n, p in m.backbone.named_parameters()}
    assert all(g is None for n, g in grads.items() if n.startswith("language_model."))
    assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith("vision_backbone."))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = None
    for _ in range(25):
        opt.zero_grad()
        _, terms = m._losses(batch, "question")
        loss = terms["colour"][0] + terms["kind"][0]
        first = float(loss) if first is None else first
        loss.backward()
        opt.step()
    assert float(loss) < 0.5 * first
    without = {k: v for k, v in batch.items() if not k.startswith("patch_")}
    with pytest.raises(ValueError, match="needs a corpus with segmentation"):
        m._losses(without, "question")
    with pytest.raises(ValueError, match="patch_loss_weight must be >= 0"):
        VLMPretrainModule(build_tiny_vlm(seed=0), patch_loss_weight=-1.0)


def test_conv_stem_towers_keep_the_token_grid_and_see_through_the_stem():
    """A conv stem (stride 2**stages) feeds each tower; the LM still gets an 8x8 grid per camera."""
    from anchoralign.models.backbones.prismatic import PrismaticBackbone, PrismaticConfig
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    bb = build_tiny_vlm(seed=0, image_size=128, patch_size=16, conv_stem=[8, 16, 16], coord_channels=True)
    assert bb.config.tower_image_size == 16 and bb.config.dino["patch_size"] == 2 and bb.num_vision_tokens == 2 * 64
    x = torch.rand(2, 2, 3, 128, 128, requires_grad=True)
    out = bb.embed_images(x)
    assert out.shape == (2, 128, bb.hidden_size)
    out[0, 5].sum().backward()  # one token of camera 0 of sample 0 depends on its own image only
    assert x.grad[0, 0].abs().sum() > 0 and x.grad[0, 1].abs().sum() == 0 and x.grad[1].abs().sum() == 0
    names = {n for n, _ in bb.named_parameters()}
    assert any(n.startswith("vision_backbone.featurizer_stem.") for n in names)
    assert any(n.startswith("vision_backbone.fused_featurizer_stem.") for n in names)
    cfg = bb.config.to_dict()
    with pytest.raises(ValueError, match="image_size=16 differs from the size it sees, 32"):
        PrismaticBackbone(PrismaticConfig.from_dict({**cfg, "conv_stem": [8, 16]}), bb.tokenizer)
    with pytest.raises(ValueError, match="not a multiple of the conv stem's stride 8"):
        build_tiny_vlm(image_size=128, patch_size=4, conv_stem=[8, 16, 16])


def test_conv_stem_backbone_round_trips(tmp_path):
    from anchoralign.models.backbones.prismatic import PrismaticBackbone
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    bb = build_tiny_vlm(seed=1, conv_stem=[8, 16], coord_channels=True).eval()
    x = torch.rand(1, 2, 3, 64, 64)
    again = PrismaticBackbone.from_pretrained(bb.save_pretrained(tmp_path / "b"))
    assert again.config.conv_stem == [8, 16] and again.config.coord_channels
    torch.testing.assert_close(again.embed_images(x), bb.embed_images(x))


def test_pretraining_stages_schedule_the_lm_after_the_towers():
    """Stage 1 (tower_steps): the LM's lr is zero; then it warms up while the vision side drops to
    vision_lr_scale; both decay on one cosine."""
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.training.pretrain_vlm import VLMPretrainModule

    m = VLMPretrainModule(build_tiny_vlm(seed=0), lr=1e-3, warmup_steps=10, max_steps=110, vision_lr_scale=0.1,
                          patch_loss_weight=1.0, tower_steps=10, min_lr_ratio=0.0)
    lm = [m.lr_factor(s, vision=False) for s in (0, 9, 10, 14, 19, 60, 109)]
    vis = [m.lr_factor(s, vision=True) for s in (0, 4, 9, 10, 60)]
    assert lm[:2] == [0.0, 0.0] and lm[2] == pytest.approx(0.1)
    assert lm[3] == pytest.approx(0.5 * 0.5 * (1 + math.cos(math.pi * 0.04)))  # half-way through the warmup
    assert lm[4] == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.09)))  # warm, on the cosine
    assert lm[5] == pytest.approx(0.5) and lm[6] == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.99)))
    assert vis[:3] == [pytest.approx(0.1), pytest.approx(0.5), pytest.approx(1.0)]
    assert vis[3] == pytest.approx(0.1) and vis[4] == pytest.approx(0.05)
    with pytest.raises(ValueError, match="set pretrain.patch_loss_weight > 0"):
        VLMPretrainModule(build_tiny_vlm(seed=0), max_steps=20, tower_steps=10)
    with pytest.raises(ValueError, match="must be in"):
        VLMPretrainModule(build_tiny_vlm(seed=0), max_steps=20, tower_steps=20, patch_loss_weight=1.0)


def test_frozen_stems_are_computed_once_per_batch_for_student_and_anchor():
    """Under LoRA the convs are frozen: the anchor teacher's tower pass reuses the student's stem
    maps of the same images (half of the stems' ~22 % of a 128 px step), and gets the same hidden states as a
    recomputation; new images, a changed stem weight or trainable stems recompute."""
    from anchoralign.models.backbones.factory import finish
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.objectives.anchor import AnchorTeacher

    bb = finish(build_tiny_vlm(seed=0, image_size=64, patch_size=16, conv_stem=[8, 16], coord_channels=True),
                {"enabled": True, "r": 4, "alpha": 8, "dropout": 0.0}, True)
    stem = bb.vision_backbone.featurizer_stem
    assert not any(p.requires_grad for p in stem.parameters())  # LoRA leaves convs frozen
    calls = []
    stem.register_forward_hook(lambda *a: calls.append(1))
    x = torch.rand(2, 2, 3, 64, 64)
    instr = ["pick up the red mug", "pick up the blue cube"]
    with torch.no_grad():
        for n, p in bb.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.5)  # adapters that change the towers' output: student != teacher
    student = bb(x, instr)
    teacher = AnchorTeacher(bb, "adapters_disabled", "teacher_towers").hidden_states(student, x, instr)
    assert len(calls) == 1  # the student ran the stem; the teacher reused its maps
    fresh = AnchorTeacher(bb, "adapters_disabled", "teacher_towers").hidden_states(student, x.clone(), instr)
    assert len(calls) == 2  # other storage: recomputed
    for a, b in zip(teacher, fresh):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (student.hidden_states[-1][:, :5] - teacher[-1][:, :5]).abs().max() > 1e-3  # adapters do act
    x.mul_(0.5)  # in place: the version changes
    bb(x, instr)
    assert len(calls) == 3
    with torch.no_grad():
        next(stem.parameters()).mul_(1.0)  # a load_state_dict-like in-place write
    bb(x, instr)
    assert len(calls) == 4
    for p in stem.parameters():
        p.requires_grad_(True)
    bb(x, instr), bb(x, instr)
    assert len(calls) == 6  # trainable stems never cache


@pytest.mark.mujoco
def test_referent_loss_reads_the_answer_state_and_teaches_where_the_named_things_are(tmp_path):
    """pretrain.referent_loss_weight: the LM's state at each question's answer regresses the position of
    what the question names; the state is the one the first answer token is predicted from."""
    from anchoralign.data.vqa import VQACorpus, collect_vqa
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.training.pretrain_vlm import SceneQADataset, VLMPretrainModule

    collect_vqa(n_scenes=3, out=tmp_path / "c", seed=0, image_size=32, heldout_fraction=0.0, progress=False)
    ds = SceneQADataset(VQACorpus(tmp_path / "c", "all"), patch_grid=8)
    batch = ds.collate([0, 1, 2])
    n_q = sum(len(q) for q in batch["questions"])
    assert batch["referent_xyz"].shape == (n_q, 2, 3) and batch["referent_mask"].shape == (n_q, 2)
    types = [t for i in range(3) for _, _, t in ds.qas[i]]
    named = batch["referent_mask"].any(1)
    assert not any(named[k] for k, t in enumerate(types) if t in ("count", "exist", "caption", "word"))
    assert all(batch["referent_mask"][k].all() for k, t in enumerate(types) if t in ("relation", "gripper", "task_direction"))
    torch.manual_seed(0)
    bb = build_tiny_vlm(seed=0).eval()
    # the returned state is the one that predicts each question's first answer token
    q1, a1 = batch["questions"][0][:3], batch["answers"][0][:3]
    loss, states, question = bb.packed_answer_loss(batch["images"][:1], [q1], [a1], return_states=True)
    n_answer = [len(bb._encode([bb.prompt.answer_text(a)])[0]) for a in a1]  # answer tokens + end
    assert question.tolist() == [k for k in range(3) for _ in range(n_answer[k])]
    assert states.shape == (sum(n_answer), bb.hidden_size)
    assert torch.allclose(loss, bb.packed_answer_loss(batch["images"][:1], [q1], [a1]))
    with torch.no_grad():
        for k, q in enumerate(q1):  # the question's prompt alone, decoded causally: its last state
            out = bb.decoder(**_prompt_inputs(bb, batch["images"][:1], q))
            assert torch.allclose(states[int((question == k).nonzero()[0])], out.last_hidden_state[0, -1], atol=1e-5)
    _, _, question = bb.packed_answer_loss(batch["images"][:2], batch["questions"][:2], batch["answers"][:2],
                                           return_states=True)
    assert question.unique().tolist() == list(range(len(batch["questions"][0]) + len(batch["questions"][1])))
    m = VLMPretrainModule(build_tiny_vlm(seed=0), lr=3e-3, patch_loss_weight=1.0, referent_loss_weight=1.0)
    answer, terms = m._losses(batch, "question")
    assert answer is not None and "referent" in terms
    terms["referent"][0].backward()
    assert m.referent_head.weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in m.backbone.named_parameters()
               if n.startswith("language_model."))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    start = None
    for _ in range(60):
        opt.zero_grad()
        _, terms = m._losses(batch, "question")
        start = float(terms["referent"][0].detach()) if start is None else start
        terms["referent"][0].backward()
        opt.step()
    tgt = batch["referent_xyz"][batch["referent_mask"]]
    mean_guess = float(torch.nn.functional.smooth_l1_loss(tgt.mean(0).expand_as(tgt), tgt, beta=0.1))
    assert float(terms["referent"][0].detach()) < 0.8 * mean_guess  # beats the best constant: it reads the input
    first = VLMPretrainModule(build_tiny_vlm(seed=0), patch_loss_weight=1.0, referent_loss_weight=1.0,
                              referent_positions="first")
    first.load_state_dict(m.state_dict())
    with torch.no_grad():
        _, t_first = first._losses(batch, "question")
        _, states, question = first.backbone.packed_answer_loss(batch["images"], batch["questions"], batch["answers"],
                                                                return_states=True)
        one_each = torch.cat([torch.ones(1, dtype=torch.bool), question[1:] != question[:-1]])  # each question's first
        pred = first.referent_head(states[one_each]).reshape(n_q, 2, 3)
        mask = batch["referent_mask"]
        expect = torch.nn.functional.smooth_l1_loss(pred[mask], batch["referent_xyz"][mask], beta=0.1)
    assert float(t_first["referent"][0]) == pytest.approx(float(expect), rel=1e-5)
    with pytest.raises(ValueError, match="referent_positions must be 'all' or 'first'"):
        VLMPretrainModule(build_tiny_vlm(seed=0), patch_loss_weight=1.0, referent_positions="last")
    with pytest.raises(ValueError, match="referent_loss_weight must be >= 0"):
        VLMPretrainModule(build_tiny_vlm(seed=0), referent_loss_weight=-1.0)
    with pytest.raises(ValueError, match="set pretrain.patch_loss_weight > 0"):
        VLMPretrainModule(build_tiny_vlm(seed=0), referent_loss_weight=1.0)
    no_dense = {k: v for k, v in batch.items() if not k.startswith("referent_")}
    with pytest.raises(ValueError, match="needs the dense targets"):
        m._losses(no_dense, "question")


def _prompt_inputs(bb, images, question):
    """The decoder inputs of one question prompt after the image tokens, as `forward` builds them."""
    a = bb._assemble(bb.embed_images(images), bb._encode([bb.prompt.question_prompt(question)]), None)
    return {"inputs_embeds": a.inputs_embeds, "attention_mask": a.attention_mask, "position_ids": a.position_ids,
            "use_cache": False}
