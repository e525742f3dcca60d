"""The target locator (models/grounding.py) and its rendered scenes (data/grounding.py)."""

import pytest
import torch
from omegaconf import OmegaConf

from anchoralign.models.grounding import (GROUNDING_SCALE, LocatorConfig, TargetLocator, first_frame_table,
                                          locator_errors_cm, locator_loss, per_episode)
from anchoralign.training.head_warmup import CachedContexts, HeadWarmupConfig, fit_locator, locate


def synthetic_scenes(n: int, seed: int, d: int = 16, tokens: int = 12):
    """Tokens that say what they show (one of 4 colours x 3 shapes, or the plate) and where (x, y in
    metres); the instruction code carries the instructed colour and shape. Only pointing answers it."""
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(n, 1, tokens, d, generator=g) * 0.05
    code = torch.zeros(n, d)
    y = torch.zeros(n, 5)
    for i in range(n):
        xy = (torch.rand(4, 2, generator=g) - 0.5) * 0.4
        kinds = torch.randperm(12, generator=g)[:3]
        slots = torch.randperm(tokens, generator=g)[:4]
        for j in range(3):  # three objects, the first is the target
            c, s = int(kinds[j]) // 3, int(kinds[j]) % 3
            raw[i, 0, slots[j], c] += 1
            raw[i, 0, slots[j], 4 + s] += 1
            raw[i, 0, slots[j], 8:10] += xy[j] * 5
        raw[i, 0, slots[3], 10] += 1  # the plate
        raw[i, 0, slots[3], 8:10] += xy[3] * 5
        c, s = int(kinds[0]) // 3, int(kinds[0]) % 3
        code[i, c] = 1
        code[i, 4 + s] = 1
        y[i] = torch.tensor([xy[0, 0], xy[0, 1], 0.05 + 0.01 * s, xy[3, 0], xy[3, 1]])
    return CachedContexts(raw.half(), None, torch.zeros(n, 1, 2, d).half(), torch.zeros(n, 8), torch.zeros(n, 2, 7),
                          torch.ones(n, 2, dtype=torch.bool), instruction=code.half()), y


class _Policy(torch.nn.Module):
    def __init__(self, d=16):
        super().__init__()
        self.locator = TargetLocator(d, 1, LocatorConfig(width=32, token_layer=0))


def test_locator_learns_to_point_and_holds_on_unseen_layouts():
    torch.manual_seed(0)
    scenes, y = synthetic_scenes(660, seed=0)
    policy = _Policy()
    before = locator_errors_cm(locate(policy, scenes), y)
    for p in policy.locator.parameters():
        p.requires_grad_(False)  # as VLAPolicy leaves it
    res = fit_locator(policy, scenes, y, HeadWarmupConfig(steps=1, locator_steps=800, locator_batch_size=32,
                                                          locator_lr=3e-3), progress=False)
    assert not any(p.requires_grad for p in policy.locator.parameters())  # frozen again after the fit
    # the held-out tenth was never fitted: unseen layouts; a guess of the middle is ~10 cm off
    assert before["target_xy_cm"] > 8
    assert res["target_xy_cm"] < 3.0 and res["plate_xy_cm"] < 3.0, res
    assert res["target_height_cm"] < 0.5, res
    fresh, y2 = synthetic_scenes(100, seed=1)
    assert locator_errors_cm(locate(policy, fresh), y2)["target_xy_cm"] < 3.5


def test_locator_restarts_keep_the_fit_with_the_lowest_held_out_error(monkeypatch):
    """`locator_restarts`: the first fit starts from the locator as it is, the others from new draws with their
    own batch order; the fit with the lowest held-out target error is the one kept; the generator is untouched."""
    import anchoralign.training.head_warmup as hw

    scenes, y = synthetic_scenes(40, seed=0)
    policy = _Policy()
    first = {k: v.clone() for k, v in policy.locator.state_dict().items()}
    starts, seeds, errors = [], [], iter([5.0, 1.0, 3.0])

    def fake_fit(policy_, loc, params, scenes_, targets, n_fit, cfg, log_fn, progress, offsets):
        starts.append({k: v.clone() for k, v in loc.state_dict().items()})
        seeds.append(cfg.seed)
        with torch.no_grad():
            loc.key.bias.fill_(float(len(starts)))  # "trained": each fit leaves its mark
        return {"target_xy_cm": next(errors), "plate_xy_cm": 0.0, "loss": 0.0}

    monkeypatch.setattr(hw, "_fit_locator", fake_fit)
    torch.manual_seed(3)
    state = torch.get_rng_state()
    res = fit_locator(policy, scenes, y, HeadWarmupConfig(steps=1, seed=2, locator_restarts=3), progress=False)
    assert torch.equal(torch.get_rng_state(), state)
    assert res["target_xy_cm"] == 1.0 and res["restart"] == 1.0
    assert float(policy.locator.key.bias[0]) == 2.0  # the second fit's weights
    assert all(torch.equal(starts[0][k], first[k]) for k in first)  # the first fit: the weights as built
    assert not torch.equal(starts[1]["key.weight"], first["key.weight"])  # the others: new draws
    assert not torch.equal(starts[1]["key.weight"], starts[2]["key.weight"])
    assert seeds == [2, 2001, 2002]
    with pytest.raises(ValueError, match="locator_restarts must be >= 1"):
        HeadWarmupConfig(locator_restarts=0)


def test_locator_units_and_layer_checks():
    pred = torch.tensor([[0.1, 0.2, 0.05, -0.1, 0.0]]) * GROUNDING_SCALE
    truth = torch.tensor([[0.1, 0.23, 0.06, -0.1, 0.04]])
    e = locator_errors_cm(pred, truth)
    assert e == pytest.approx({"target_xy_cm": 3.0, "target_height_cm": 1.0, "plate_xy_cm": 4.0}, abs=1e-4)
    assert float(locator_loss(pred, truth)) > 0 and float(locator_loss(truth * GROUNDING_SCALE, truth)) == 0
    with pytest.raises(ValueError, match="token_layer=4 is not a decoder layer"):
        TargetLocator(16, 4, LocatorConfig(token_layer=4))


def test_locator_reads_its_layers_side_by_side():
    """token_layer=[0, 2]: each token's states from layers 0 and 2 concatenated; layer 1 is not read.
    A list from YAML becomes a tuple (the config stays hashable), and repeats are refused."""
    from omegaconf import OmegaConf

    cfg = LocatorConfig(width=8, token_layer=OmegaConf.create([0, 2]), camera=None)
    assert cfg.token_layer == (0, 2) and cfg.layers == (0, 2) and LocatorConfig(token_layer=1).layers == (1,)
    torch.manual_seed(0)
    loc = TargetLocator(16, 3, cfg)
    assert loc.norm.normalized_shape == (32,)
    states, code = [torch.randn(2, 6, 16) for _ in range(3)], torch.randn(2, 16)
    out = loc.read(tuple(states), code)
    torch.testing.assert_close(out, loc(torch.cat([states[0], states[2]], -1), code))
    torch.testing.assert_close(loc.read((states[0], torch.randn(2, 6, 16), states[2]), code), out)
    assert (loc.read((states[0], states[1], torch.randn(2, 6, 16)), code) - out).abs().max() > 1e-3
    with pytest.raises(ValueError, match="distinct layers"):
        LocatorConfig(token_layer=[0, 0])


def test_camera_pointing_reads_only_that_cameras_tokens():
    torch.manual_seed(0)
    loc = TargetLocator(16, 1, LocatorConfig(width=8, camera=1, token_layer=0), num_cameras=2)
    v, code = torch.randn(3, 12, 16), torch.randn(3, 16)
    out = loc(v, code)
    other = v.clone()
    other[:, :6] = torch.randn(3, 6, 16)  # camera 0's tokens: not read
    torch.testing.assert_close(loc(other, code), out)
    moved = v.clone()
    moved[:, 6:] = torch.randn(3, 6, 16)  # camera 1's: read
    assert (loc(moved, code) - out).abs().max() > 1e-3
    with pytest.raises(ValueError, match="11 vision tokens, not a multiple of the 2 cameras"):
        loc(torch.randn(1, 11, 16), code[:1])
    with pytest.raises(ValueError, match="camera=2 but the backbone has 2 camera"):
        TargetLocator(16, 1, LocatorConfig(camera=2, token_layer=0), num_cameras=2)
    with pytest.raises(ValueError, match="read_at must be one of"):
        LocatorConfig(read_at="sometimes")


def test_first_frame_table_gives_every_frame_its_episodes_first_answer():
    episode, frame = torch.tensor([3, 3, 3, 0, 0]), torch.tensor([0, 1, 2, 1, 0])
    answers = torch.arange(25.0).view(5, 5)
    table = first_frame_table(episode, frame, answers)
    assert table.shape == (4, 5) and table[1:3].isnan().all()
    torch.testing.assert_close(per_episode(table, torch.tensor([0, 3, 3])), answers[[4, 0, 0]])
    with pytest.raises(KeyError, match=r"episodes \[1, 7\]"):
        per_episode(table, torch.tensor([1, 0, 7]))


def _located_policy(read_at: str, **locator):
    from anchoralign.models.policy import build_policy

    cfg = OmegaConf.create({
        "backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": False, "num_cameras": 2,
                     "lora": {"enabled": False}},
        "action_head": {"_target_": "anchoralign.models.heads.BridgeAttentionHead", "_partial_": True, "chunk_size": 4},
        "policy": {"num_action_queries": 4, "finetune": "frozen", "locator": {"read_at": read_at, **locator}}})
    torch.manual_seed(0)
    return build_policy(cfg).eval()


def test_rollouts_act_on_the_episodes_first_reading():
    """read_at=first: the locator reads an episode's first observation and the policy keeps acting on
    it until reset(); read_at=every reads each observation."""
    import numpy as np

    from _policy_inputs import Obs, stats
    from anchoralign.models.rollout import VLARolloutPolicy

    meta = {"cameras": ["front", "wrist"], "image_size": 64}
    r = VLARolloutPolicy(_located_policy("first"), stats(), meta)
    r.reset()
    r.act_chunk(Obs(0))
    first = r.episode_grounding.clone()
    latched = r.act_chunk(Obs(1))
    torch.testing.assert_close(r.episode_grounding, first)
    r.reset()
    fresh = r.act_chunk(Obs(1))
    assert (r.episode_grounding - first).abs().max() > 1e-4
    assert np.abs(latched - fresh).max() > 1e-5  # the head acts on the reading it is given
    every = VLARolloutPolicy(_located_policy("every"), stats(), meta)
    every.reset()
    every.act_chunk(Obs(0))
    np.testing.assert_allclose(every.act_chunk(Obs(1)), fresh, atol=1e-5)
    assert every.episode_grounding is None


def test_the_locator_trains_neither_the_backbone_nor_through_the_action_loss():
    """It reads stop-gradient states, and the head reads its answer detached: L_action moves neither."""
    from anchoralign.data.schema import Batch
    from anchoralign.models.policy import build_policy

    cfg = OmegaConf.create({
        "backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": False, "num_cameras": 2,
                     "lora": {"enabled": True, "r": 4, "alpha": 8}},
        "action_head": {"_target_": "anchoralign.models.heads.BridgeAttentionHead", "_partial_": True, "chunk_size": 4},
        "policy": {"num_action_queries": 4, "finetune": "lora", "locator": {"token_layer": 0}}})
    torch.manual_seed(0)
    policy = build_policy(cfg)
    b = Batch(images=torch.rand(2, 2, 3, 64, 64), instructions=["pick up the red mug"] * 2, proprio=torch.randn(2, 8),
              actions=torch.rand(2, 4, 7), action_is_pad=torch.zeros(2, 4, dtype=torch.bool),
              episode_index=torch.zeros(2, dtype=torch.long), frame_index=torch.arange(2))
    out = policy(b)
    assert out.head_context.grounding.shape == (2, 5)
    # the code is the instruction alone: other images, the same code
    b2 = Batch(**{**b.__dict__, "images": torch.rand(2, 2, 3, 64, 64)})
    torch.testing.assert_close(policy.instruction_code(policy.backbone(b2.images, b2.instructions)),
                               policy.instruction_code(out.backbone))
    out.action.loss.backward()
    assert all(p.grad is None for p in policy.locator.parameters())
    assert policy.locator_projector.weight.grad is not None  # the head does read the answer
    # it trains only inside the warm-up's fit_locator, which unfreezes it there
    assert not any(p.requires_grad for p in policy.locator.parameters())
    assert all(p.requires_grad for p in policy.locator_projector.parameters())
    policy.zero_grad(set_to_none=True)
    for p in policy.locator.parameters():
        p.requires_grad_(True)
    out = policy(b)
    locator_loss(out.head_context.grounding, torch.zeros(2, 5)).backward()
    lora = [p for n, p in policy.backbone.named_parameters() if "lora_" in n]
    assert lora and all(p.grad is None for p in lora)
    assert policy.action_queries.grad is None
    assert any(p.grad is not None for p in policy.locator.parameters())


@pytest.mark.mujoco
def test_rendered_scenes_carry_the_worlds_positions():
    from anchoralign.data.grounding import render_scenes, scene_grounding
    from anchoralign.data.normalize import NormStats
    from anchoralign.sim.tabletop.scene import sample_scene

    import numpy as np

    ns = NormStats(-np.ones(7), np.ones(7), -np.ones(8), np.ones(8))
    scenes = render_scenes(2, ns, chunk_size=3, image_size=32, seed=5, progress=False)
    assert len(scenes) == 2 and scenes.grounding.shape == (2, 5)
    s = scenes[1]
    assert s.images.shape == (2, 3, 32, 32) and s.action_is_pad.all() and s.actions.shape == (3, 7)
    assert "pick up the" in s.instruction
    np.testing.assert_allclose(s.proprio.numpy(), ns.normalize_proprio(scenes.proprio[1]), atol=1e-6)
    # the label is the scene's own target: redraw the scene from the recorded seed
    from anchoralign.data.grounding import SCENE_SEED_BASE
    again = sample_scene(SCENE_SEED_BASE + 5 * 100_003 + 1, robot_noise=0.05)
    np.testing.assert_allclose(scenes.grounding[1], scene_grounding(again), atol=1e-6)


def test_locator_reads_experiment_scores_its_variants():
    """experiments/locator_reads.py fits the product locator per variant and scores it by phase."""
    from experiments.locator_reads import PHASES, Variant, run_variant

    fit, y = synthetic_scenes(500, seed=0)
    val, yv = synthetic_scenes(60, seed=1)
    d = {"scenes": {"raw": fit.raw, "code": fit.instruction, "y": y},
         "val": {"raw": val.raw, "code": val.instruction, "y": yv, "phase": torch.linspace(0, 0.99, 60)},
         "num_cameras": 1, "hidden": 16}
    r = run_variant(d, Variant.parse("front:400:600:32"), heldout=100)
    assert set(r) == {"fit_s", "held-out scenes", *(p[0] for p in PHASES)}
    assert r["held-out scenes"]["mean"] < 5 and r["val first fifth"]["median"] < 5  # it learnt to point
    assert 0 <= r["val 20-40 %"]["over_8cm"] <= 100
    with pytest.raises(ValueError, match="camera:scenes:steps"):
        Variant.parse("wrist:10:10")
    with pytest.raises(ValueError, match="only 400 are not held out"):
        run_variant(d, Variant("all", 450, 10), heldout=100)


def test_offset_reads_experiment_scores_its_variants():
    """experiments/offset_reads.py fits the product's OffsetLocator on the second camera's tokens."""
    from experiments.offset_reads import BINS, run_variant

    scenes, y = synthetic_scenes(500, seed=0)
    raw = torch.cat([torch.randn_like(scenes.raw) * 0.05, scenes.raw], dim=2)  # camera 0: nothing to see
    d = {"raw": raw, "code": scenes.instruction, "gripper": y[:, :2], "world": y[:, :2] * 0.5,
         "num_cameras": 2, "hidden": 16, "tokens": raw.shape[2]}
    r = run_variant(d, "gripper", True, heldout=100, steps=600)
    assert set(r) == {"fit_s", "mean", "median", "p90", "slope", *(f"{lo:g}-{hi:g} cm" for lo, hi in BINS)}
    assert r["mean"] < 5 and 0.5 < r["slope"] < 1.5, r  # it learnt to point (a guess of the middle: ~10 cm)
    assert run_variant(d, "world", False, heldout=100, steps=50)["mean"] > 0


# --- the wrist refinement (policy.locator.refine_camera) -----------------------------------------

def _down_axis_angle(yaw: float):
    """Proprio's axis-angle of a gripper pointing straight down with its x axis at `yaw` (robosuite's maths)."""
    import numpy as np
    from robosuite.utils.transform_utils import mat2quat, quat2axisangle

    x, z = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([0.0, 0.0, -1.0])
    return torch.tensor(quat2axisangle(mat2quat(np.stack([x, np.cross(z, x), z], axis=1))), dtype=torch.float32)


def test_heading_reads_the_grippers_yaw_from_proprio_and_offsets_invert():
    from anchoralign.models.grounding import gripper_offset, heading, rotate_xy

    for yaw in (-2.8, -1.0, 0.0, 0.4, 1.5707963, 3.0):
        assert abs(float(heading(_down_axis_angle(yaw)[None])[0]) - yaw) < 1e-4
    rot = rotate_xy(torch.tensor([[0.0, -0.02]]), torch.tensor([1.5707963]))
    torch.testing.assert_close(rot, torch.tensor([[0.02, 0.0]]), atol=1e-6, rtol=0)
    eef = torch.tensor([[0.10, -0.05, 0.9]])
    aa = _down_axis_angle(0.7)[None]
    off = gripper_offset(torch.tensor([[0.13, -0.01]]), eef, aa)
    assert abs(float(off.norm()) - 0.05) < 1e-6  # a rotation: the distance is kept
    torch.testing.assert_close(eef[:, :2] + rotate_xy(off, heading(aa)), torch.tensor([[0.13, -0.01]]))


def test_refine_answer_replaces_the_target_only_near_the_first_answer_at_hover_height():
    from anchoralign.models.grounding import refine_answer
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z

    cfg = LocatorConfig(refine_camera=1, refine_radius=0.06, refine_height=(0.07, 0.14))
    first = torch.tensor([[1.0, 0.0, 0.5, -1.0, 2.0]])  # scaled: target (0.1, 0) m, plate (-0.1, 0.2) m
    current = first + torch.tensor([[0.1, 0.1, 0.0, 0.0, 0.0]])
    aa = _down_axis_angle(1.5707963)[None]
    reading = torch.tensor([[0.0, -0.2]])  # 2 cm along the gripper's -y, i.e. world +x at this heading
    near = torch.tensor([[0.12, 0.01, TABLE_TOP_Z + 0.10]])
    out = refine_answer(first, current, reading, near, aa, cfg)
    torch.testing.assert_close(out[:, :2], torch.tensor([[1.4, 0.1]]), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[:, 2:], first[:, 2:])  # height and plate: the first answer's
    for far in ([0.17, 0.01, TABLE_TOP_Z + 0.10], [0.12, 0.01, TABLE_TOP_Z + 0.20], [0.12, 0.01, TABLE_TOP_Z + 0.03]):
        torch.testing.assert_close(refine_answer(first, current, reading, torch.tensor([far]), aa, cfg), current)
    with pytest.raises(ValueError, match="read_at=first"):
        LocatorConfig(refine_camera=1, read_at="every")
    with pytest.raises(ValueError, match="other than"):
        LocatorConfig(refine_camera=0, camera=0)
    with pytest.raises(ValueError, match="refine_height"):
        LocatorConfig(refine_camera=1, refine_height=(0.1, 0.05))


def test_episode_answers_latch_the_last_reading_frame_by_frame():
    """What a rollout acts on at each frame: the first answer until the gripper reaches it, then each
    reading while it hovers there, then the last one (the descent, the lift: out of the band)."""
    from anchoralign.models.grounding import episode_answers
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z

    cfg = LocatorConfig(refine_camera=1)
    first = torch.tensor([[1.0, 0.0, 0.5, 0.0, 0.0], [-1.0, -1.0, 0.5, 0.0, 0.0]])
    z = TABLE_TOP_Z + torch.tensor([0.2, 0.1, 0.1, 0.1, 0.03, 0.2])  # approach, hover x3, descent, lift
    xy = torch.tensor([[0.3, 0.3], [0.11, 0.0], [0.105, 0.0], [0.1, 0.0], [0.1, 0.0], [0.1, 0.0]])
    pos = torch.cat([xy, z[:, None]], 1)
    reading = torch.tensor([[0.0, 0.0], [0.05, 0.0], [0.1, 0.0], [0.15, 0.0], [0.9, 0.0], [0.9, 0.0]])
    aa = _down_axis_angle(0.0)[None].expand(6, 3)
    # episode 0's six frames in a shuffled order, and episode 1's frame 0 only
    order = torch.tensor([3, 0, 5, 1, 4, 2])
    ep = torch.cat([torch.zeros(6, dtype=torch.long), torch.ones(1, dtype=torch.long)])
    fr = torch.cat([order, torch.zeros(1, dtype=torch.long)])
    table = episode_answers(first, ep, fr, torch.cat([reading[order], reading[:1]]), torch.cat([pos[order], pos[:1]]),
                            torch.cat([aa[order], aa[:1]]), cfg)
    assert table.shape == (2, 6, 5)
    xs = table[0, :, 0].tolist()
    expect = [1.0, 1.15, 1.15, 1.15, 1.15, 1.15]  # x = 10 * (eef x + reading / 10)
    assert xs == pytest.approx(expect, abs=1e-5), xs
    assert table[1, 0].tolist() == pytest.approx(first[1].tolist()) and bool(table[1, 1:].isnan().all())
    rows = per_episode(table, torch.tensor([0, 0]), torch.tensor([5, 1]))
    assert rows[:, 0].tolist() == pytest.approx([1.15, 1.15], abs=1e-5)
    with pytest.raises(KeyError, match=r"\(1, 3\)"):
        per_episode(table, torch.tensor([1]), torch.tensor([3]))
    with pytest.raises(ValueError, match="frames' indices"):
        per_episode(table, torch.tensor([0]))


def test_episode_answers_hold_a_reading_over_the_frames_not_cached():
    """head_warmup.frame_stride=N caches every N-th frame: each reading then stands for the N - 1 frames
    after it (hold), as a rollout re-reading every N steps acts on its last reading in between."""
    from anchoralign.models.grounding import episode_answers
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z

    cfg = LocatorConfig(refine_camera=1)
    first = torch.tensor([[1.0, 0.0, 0.5, 0.0, 0.0]])
    fr = torch.tensor([0, 2, 4])  # a 6-frame episode cached at stride 2 (frames 1, 3, 5 not read)
    pos = torch.tensor([[0.1, 0.0, TABLE_TOP_Z + 0.1]]).expand(3, 3)  # hovering at the first answer
    reading = torch.tensor([[0.01, 0.0], [0.02, 0.0], [0.03, 0.0]])
    aa = _down_axis_angle(0.0)[None].expand(3, 3)
    ep = torch.zeros(3, dtype=torch.long)
    held = episode_answers(first, ep, fr, reading, pos, aa, cfg, hold=1)
    xs = held[0, :, 0].tolist()
    assert xs == pytest.approx([1.01, 1.01, 1.02, 1.02, 1.03], abs=1e-5), xs  # T = last cached frame + 1
    # without hold the frames not read have no answer (a finetuning batch on them is refused)
    bare = episode_answers(first, ep, fr, reading, pos, aa, cfg)
    assert bool(bare[0, [1, 3]].isnan().all()) and torch.equal(bare[0, [0, 2, 4]], held[0, [0, 2, 4]])
    # a hold shorter than the gap leaves the far frames NaN
    sparse = episode_answers(first, ep[:2], torch.tensor([0, 4]), reading[[0, 2]], pos[:2], aa[:2], cfg, hold=2)
    assert sparse[0, :3].isfinite().all() and bool(sparse[0, 3].isnan().all())
    with pytest.raises(ValueError, match="hold must be >= 0"):
        episode_answers(first, ep, fr, reading, pos, aa, cfg, hold=-1)


def test_a_refining_rollout_moves_its_answer_only_near_the_target():
    import numpy as np

    from _policy_inputs import Obs, stats
    from anchoralign.models.rollout import VLARolloutPolicy
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z

    policy = _located_policy("first", refine_camera=1)
    assert policy.refines_locator and not any(p.requires_grad for p in policy.offset_locator.parameters())
    r = VLARolloutPolicy(policy, stats(), {"cameras": ["front", "wrist"], "image_size": 64})
    r.reset()
    far = Obs(0)
    far.proprio = np.array([0.9, 0.9, TABLE_TOP_Z + 0.3, *_down_axis_angle(0.0).tolist(), 0.04, -0.04], np.float32)
    r.act_chunk(far)
    first = r.episode_grounding.clone()
    torch.testing.assert_close(r.episode_answer, first)  # far from its first answer: nothing to refine
    near = Obs(1)
    g = first[0] / GROUNDING_SCALE
    near.proprio = np.array([float(g[0]), float(g[1]), TABLE_TOP_Z + 0.1, *_down_axis_angle(0.0).tolist(), 0.04, -0.04],
                            np.float32)
    r.act_chunk(near)
    torch.testing.assert_close(r.episode_grounding, first)  # the first answer stays
    moved = r.episode_answer.clone()
    assert (moved[:, :2] - first[:, :2]).abs().max() > 1e-4 and torch.equal(moved[:, 2:], first[:, 2:])
    r.act_chunk(far)  # away again: the last reading is kept
    torch.testing.assert_close(r.episode_answer, moved)
    r.reset()
    assert r.episode_grounding is None and r.episode_answer is None


@pytest.mark.mujoco
def test_hover_scenes_put_the_gripper_above_the_target():
    import numpy as np

    from _policy_inputs import stats
    from anchoralign.data.grounding import render_hover_scenes
    from anchoralign.models.grounding import gripper_offset, heading
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z

    s = render_hover_scenes(4, stats(), 4, image_size=32, radius=0.05, heights=(0.08, 0.12), progress=False)
    raw = torch.from_numpy(s.proprio)
    h = raw[:, 2] - TABLE_TOP_Z
    assert bool(((h > 0.079) & (h < 0.121)).all()), h
    off = gripper_offset(torch.from_numpy(s.grounding[:, :2]), raw[:, :3], raw[:, 3:6])
    assert float(off.norm(dim=1).max()) < 0.0505 and float(off.norm(dim=1).std()) > 1e-3
    yaw = heading(raw[:, 3:6])
    assert float(yaw.std()) > 0.05  # headings drawn per scene
    assert all(f["wrist"].shape == (32, 32, 3) and f["wrist"].std() > 0 for f in s.frames)
    with pytest.raises(ValueError, match="heights"):
        render_hover_scenes(1, stats(), 4, heights=(0.1, 0.1))
    assert np.isfinite(s.proprio).all()


def test_the_diagnostic_reads_a_refining_policys_frames_as_a_rollout_reaches_them(tmp_path):
    """analysis/diagnostic.py: a frame's action chunk is the one the policy gives after the frames before
    it moved its answer, whether the frame is asked alone or with the whole episode."""
    import numpy as np

    from _policy_inputs import stats
    from anchoralign.analysis.diagnostic import PolicyFramePredictor
    from anchoralign.data.lerobot.reader import LeRobotSource
    from anchoralign.testing.lerobot import write_synthetic_dataset

    root = tmp_path / "tiny"
    write_synthetic_dataset(root, n_episodes=1, image_size=64, lengths=(8, 8), codec="h264")
    source = LeRobotSource(root)
    everywhere = {"refine_camera": 1, "refine_radius": 100.0, "refine_height": (-100.0, 100.0)}  # always refines
    refining = PolicyFramePredictor(_located_policy("first", **everywhere), stats(), source, language_probe="align_head")
    whole = refining.action_chunks(0, np.arange(8))
    np.testing.assert_allclose(refining.action_chunks(0, np.array([5, 2])), whole[[5, 2]], atol=1e-5)
    plain = PolicyFramePredictor(_located_policy("first"), stats(), source, language_probe="align_head")
    assert np.abs(plain.action_chunks(0, np.arange(8)) - whole).max() > 1e-5  # the refined answers reach the head


def test_token_positions_add_each_slots_learnt_xy_to_what_its_token_predicts():
    """token_positions: the pointed-at mean is over (token's own prediction + its slot's learnt x/y)."""
    torch.manual_seed(0)
    slots, d = 6, 16
    loc = TargetLocator(d, 1, LocatorConfig(width=8, camera=1, token_positions=True), num_cameras=2, tokens_per_camera=slots)
    assert loc.token_xy.shape == (slots, 2)  # one camera's slots
    vision, code = torch.randn(3, 2 * slots, d), torch.randn(3, d)
    plain = loc(vision, code)
    with torch.no_grad():
        loc.token_xy.copy_(torch.tensor([[0.5, -1.0]]).expand(slots, 2))  # the same shift everywhere ...
    torch.testing.assert_close(loc(vision, code)[:, :2], plain[:, :2] + torch.tensor([0.5, -1.0]))  # ... shifts the mean
    torch.testing.assert_close(loc(vision, code)[:, 3:], plain[:, 3:] + torch.tensor([0.5, -1.0]))  # plate likewise
    with torch.no_grad():
        loc.token_xy.zero_()
        loc.token_xy[2] = torch.tensor([100.0, 0.0])  # one slot far away pulls by its attention weight
    moved = loc(vision, code)[:, 0] - plain[:, 0]
    assert bool((moved > 0).all()) and bool((moved < 100).all())
    with pytest.raises(ValueError, match="fixed number of vision tokens"):
        TargetLocator(d, 1, LocatorConfig(token_positions=True), 1, None)
    with pytest.raises(ValueError, match="6 token slots, got 5"):
        TargetLocator(d, 1, LocatorConfig(token_positions=True, camera=None), 1, slots)(torch.zeros(1, 5, d), torch.zeros(1, d))


def test_the_head_reads_the_answer_relative_to_the_gripper():
    """policy.locator.relative: the answer's target and plate x/y minus the gripper's, the gripper's read back
    out of the normalised proprio through the run's bounds; refused until the bounds are set."""
    p = _located_policy("first", relative=True)
    answer = torch.tensor([[1.0, -2.0, 0.5, 3.0, 0.25]])
    proprio = torch.zeros(1, 8)
    proprio[0, :2] = torch.tensor([-1.0, 0.5])  # q01 of x; 3/4 of the way from q01 to q99 in y
    with pytest.raises(RuntimeError, match="set_proprio_bounds"):
        p.answer_features(proprio, answer)
    p.set_proprio_bounds([0.1, -0.2, 0, 0, 0, 0, 0, 0], [0.3, 0.2, 1, 1, 1, 1, 1, 1])
    eef = torch.tensor([0.1, 0.1]) * GROUNDING_SCALE  # metres -> answer units
    want = torch.cat([answer[0], answer[0, :2] - eef, answer[0, 3:5] - eef])
    torch.testing.assert_close(p.answer_features(proprio, answer)[0], want)
    assert p.locator_projector.in_features == 9
    assert p.proprio_token(proprio, answer).shape == (1, 1, p.hidden_size)
    assert "proprio_xy_bounds" in p.state_dict()  # checkpoints and exports carry them
    with pytest.raises(ValueError, match="q99 >= q01"):
        p.set_proprio_bounds([0.3, 0.2] + [0] * 6, [0.1, -0.2] + [1] * 6)
    # a rollout reads the gripper back with the stats it normalises the proprio with
    from _policy_inputs import stats
    from anchoralign.models.rollout import VLARolloutPolicy

    r = VLARolloutPolicy(_located_policy("first", relative=True), stats(), {"cameras": ["front", "wrist"], "image_size": 64})
    torch.testing.assert_close(r.policy.proprio_xy_bounds[:, 0], torch.tensor([stats().proprio_q01[0], stats().proprio_q99[0]],
                                                                              dtype=torch.float32))
    from anchoralign.training.module import AnchorAlignModule, ObjectiveConfig, OptimConfig

    m = AnchorAlignModule(_located_policy("first", relative=True), ObjectiveConfig(lambda_anchor=0.0), OptimConfig(),
                          norm_stats=stats())
    assert bool(m.policy.proprio_xy_bounds.isfinite().all())  # a module given the stats (no trainer) sets them
    plain = _located_policy("first")
    torch.testing.assert_close(plain.answer_features(proprio, answer), answer)
    assert plain.locator_projector.in_features == 5
