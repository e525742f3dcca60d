"""Head warm-up (LP-FT): the cache holds exactly what the head reads, training on it fits, resumes skip it."""

from types import SimpleNamespace

import pytest
import torch
from omegaconf import OmegaConf

from anchoralign.data.schema import Batch
from anchoralign.models.policy import build_policy
from anchoralign.training.head_warmup import HeadWarmup, HeadWarmupConfig, cache_contexts, concat, fit_head, head_l1

CONFIG = {
    "backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": False, "num_cameras": 2,
                 "lora": {"enabled": True, "r": 4, "alpha": 8}},
    "action_head": {"_target_": "anchoralign.models.heads.BridgeAttentionHead", "_partial_": True, "chunk_size": 4,
                    "num_heads": 4},
    "policy": {"num_action_queries": 4, "finetune": "lora", "raw_features": "vision_text"},
}
INSTR = ["pick up the red mug", "pick up the blue can and place it on the plate"]


def batches(n=3, B=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        a = torch.rand(B, 4, 7, generator=g) * 2 - 1
        a[..., 6] = (a[..., 6] > 0).float()
        pad = torch.zeros(B, 4, dtype=torch.bool)
        pad[0, 3] = True
        out.append(Batch(images=torch.rand(B, 2, 3, 64, 64, generator=g), instructions=[INSTR[(i + j) % 2] for j in range(B)],
                         proprio=torch.randn(B, 8, generator=g), actions=a, action_is_pad=pad,
                         episode_index=torch.zeros(B, dtype=torch.long), frame_index=torch.arange(B)))
    return out


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return build_policy(OmegaConf.create(CONFIG))


def test_cached_context_gives_the_heads_own_prediction(policy):
    data = batches()
    cache = cache_contexts(policy, data, progress=False)
    L, d = policy.backbone.num_layers, policy.hidden_size
    assert len(cache) == 12 and cache.raw.shape[:2] == (12, L) and cache.raw.shape[-1] == d
    assert cache.queries.shape == (12, L, 4, d) and cache.raw.dtype == torch.float16
    assert cache.raw_mask is not None  # vision_text: the two prompts differ in length
    b = data[1]
    policy.eval()
    with torch.no_grad():
        direct = policy.predict_actions(b.images, b.instructions, b.proprio)
        cached = policy.action_head.predict(cache.context(torch.arange(4, 8), policy))
    torch.testing.assert_close(cached, direct, atol=2e-2, rtol=0)  # fp16 storage
    both = concat([cache, cache_contexts(policy, data[:1], progress=False)])
    assert len(both) == 16 and torch.equal(both.actions[12:], data[0].actions)


def test_fit_head_fits_the_cache_and_moves_only_the_head(policy):
    cache = cache_contexts(policy, batches(n=2), progress=False)
    before = head_l1(policy, cache)
    frozen = {n: p.detach().clone() for n, p in policy.backbone.named_parameters()}
    q = policy.action_queries.detach().clone()
    curve = fit_head(policy, cache, HeadWarmupConfig(steps=300, batch_size=8, lr=3e-3), progress=False)
    after = head_l1(policy, cache)
    assert len(curve) == 3 and after < 0.6 * before, (before, after)
    assert all(torch.equal(p, frozen[n]) for n, p in policy.backbone.named_parameters())
    assert torch.equal(policy.action_queries, q)


def test_warmup_skips_resumed_runs_and_checks_its_settings():
    cb = HeadWarmup(steps=10)
    trainer = SimpleNamespace(ckpt_path="last.ckpt", global_step=0, datamodule=None)
    cb.on_fit_start(trainer, None)  # a resumed run: nothing to do, nothing touched
    assert cb.result == {}
    fresh = SimpleNamespace(ckpt_path=None, global_step=0, datamodule=None)
    HeadWarmup(steps=10).on_fit_start(fresh, SimpleNamespace())  # VLM pretraining: no policy, nothing to do
    with pytest.raises(ValueError, match="needs the run's DataModule"):
        HeadWarmup(steps=10).on_fit_start(fresh, SimpleNamespace(policy=None))
    with pytest.raises(ValueError, match="steps must be >= 0"):
        HeadWarmupConfig(steps=-1)
    with pytest.raises(ValueError, match="min_lr_ratio in"):
        HeadWarmupConfig(steps=1, min_lr_ratio=2)


def test_train_py_warms_the_head_up_before_finetuning(dataset, tmp_path):
    """`callbacks.head_warmup.steps=N`: N cached head steps logged as warmup/*, then finetuning."""
    from anchoralign.training.run import main as run_main

    from test_train import composed, read_scalars, small

    cfg = composed(small(dataset, tmp_path, ["callbacks.head_warmup.steps=20", "callbacks.head_warmup.batch_size=8",
                                             "callbacks.head_warmup.cache_batch_size=4",
                                             "callbacks.head_warmup.locator_scenes=6",
                                             "callbacks.head_warmup.locator_steps=100",
                                             "callbacks.head_warmup.locator_batch_size=4",
                                             "callbacks.head_warmup.hover_scenes=6",
                                             "callbacks.head_warmup.hover_steps=20"]))
    m = run_main(cfg)
    assert m["global_step"] == 3
    scalars = read_scalars(tmp_path / "tb")
    assert len(scalars["warmup/loss_action"]) == 1 and scalars["warmup/val_loss_action"][0] > 0
    assert "train/loss_action" in scalars
    # the default policy has a target locator: it learnt from rendered scenes first, one held out
    assert len(scalars["warmup/loss_locator"]) == 1
    assert 0 < scalars["warmup/locator_heldout_target_xy_cm"][0] < 100
    # it reads each episode's first frame (policy.locator.read_at=first): one answer per episode, kept
    # in the checkpoint for a resumed run (which skips the warm-up)
    ckpt = torch.load(next(tmp_path.rglob("last.ckpt")), map_location="cpu", weights_only=True)
    table = ckpt["anchoralign"]["episode_grounding"]
    # the default also refines it by the wrist camera: an answer per frame ([episodes, frames, 5])
    assert table.shape[0] == 3 and table.shape[2] == 5 and bool(table[:, 0].isfinite().all())  # 3 episodes
    assert float(table[:, 0, :2].std(0).min()) > 0  # episodes differ: not one answer broadcast


def test_train_py_warms_a_refining_locator_and_finetunes_on_its_per_frame_answers(dataset, tmp_path):
    """policy.locator.refine_camera=1: the OffsetLocator learns from hover scenes after the locator, and
    every demo frame gets the answer a rollout would have reached there, kept in the checkpoint."""
    from anchoralign.models.artefact import load_policy
    from anchoralign.training.run import main as run_main

    from test_train import composed, read_scalars, small

    cfg = composed(small(dataset, tmp_path, ["callbacks.head_warmup.steps=10", "callbacks.head_warmup.batch_size=8",
                                             "callbacks.head_warmup.cache_batch_size=4",
                                             "callbacks.head_warmup.locator_scenes=6",
                                             "callbacks.head_warmup.locator_steps=20",
                                             "callbacks.head_warmup.locator_batch_size=4",
                                             "callbacks.head_warmup.hover_scenes=6",
                                             "callbacks.head_warmup.hover_steps=30",
                                             # every 3rd demo frame cached (the first test caches all)
                                             "callbacks.head_warmup.frame_stride=3",
                                             "policy.locator.refine_camera=1", "policy.locator.relative=true"]))
    m = run_main(cfg)
    assert m["global_step"] == 3
    scalars = read_scalars(tmp_path / "tb")
    assert len(scalars["warmup/loss_offset_locator"]) == 1
    assert 0 < scalars["warmup/offset_locator_heldout_offset_xy_cm"][0] < 100
    ckpt = torch.load(next(tmp_path.rglob("last.ckpt")), map_location="cpu", weights_only=True)
    table = ckpt["anchoralign"]["episode_grounding"]
    assert table.dim() == 3 and table.shape[0] == 3 and table.shape[2] == 5  # [episodes, frames, 5]
    # frames 0, 3, 6, ... of the train episodes were cached; every frame of every episode has an answer
    # (the one read at the last cached frame before it), which the finetuning batches read
    from anchoralign.data.datamodule import split_episodes
    from anchoralign.data.lerobot.reader import LeRobotSource

    src = LeRobotSource(root=dataset)
    lengths = [src.episode_length(e) for e in range(src.num_episodes)]
    train_eps, _ = split_episodes(src.num_episodes, cfg.data.val_fraction, cfg.data.seed)
    assert m["head_warmup"]["frames"] == sum(-(-lengths[e] // 3) for e in train_eps)
    for e, n in enumerate(lengths):
        assert bool(table[e, :n].isfinite().all()), (e, n)
    lp = load_policy(next(tmp_path.rglob("export")))
    assert lp.policy.refines_locator  # the export rebuilds the refinement
    # and carries the proprio bounds its relative reading un-normalises the gripper with (the run's own)
    want = torch.tensor([lp.norm_stats.proprio_q01[:2], lp.norm_stats.proprio_q99[:2]], dtype=torch.float32)
    torch.testing.assert_close(lp.policy.proprio_xy_bounds, want)


from test_train import dataset  # noqa: E402,F401  (the synthetic LeRobot dataset fixture)


def test_the_cache_sees_frames_as_the_rollout_does():
    """Trained with random crops, a policy is rolled out on the centre crop (models/rollout.py):
    the warm-up caches that view, not the raw frame."""
    from anchoralign.data.schema import Sample
    from anchoralign.data.transforms import center_crop_resize
    from anchoralign.training.head_warmup import EvalViewCollate

    imgs = torch.rand(2, 3, 32, 32)
    s = Sample(images=imgs, instruction="x", proprio=torch.zeros(8), actions=torch.zeros(4, 7),
               action_is_pad=torch.zeros(4, dtype=torch.bool), episode_index=0, frame_index=0)
    cropped = EvalViewCollate(0.9)([s]).images[0]
    torch.testing.assert_close(cropped, center_crop_resize(imgs, 0.9))
    assert not torch.allclose(cropped, imgs)
    assert torch.equal(EvalViewCollate(None)([s]).images[0], imgs)
