"""The dataset and rollout diagnostics: scoring, the ground-truth sanity check, Pearson guards."""

import numpy as np
import pytest

from anchoralign.analysis.diagnostic import (
    DiagnosticPolicy, GroundTruthPredictor, pearson, run_dataset_diagnostic, score_axis,
    summarize_rollouts)
from anchoralign.analysis.diagnostic_labels import AXES, NO_LABEL, action_head_labels


class ArraySource:
    """A minimal in-memory EpisodeSource (only what the diagnostic reads)."""

    def __init__(self, episodes):
        self._eps = episodes

    @property
    def num_episodes(self):
        return len(self._eps)

    def episode_length(self, ep):
        return len(self._eps[ep])

    def actions(self, ep):
        return self._eps[ep]

    def instruction(self, ep):
        return "put the red cube on the plate"


def pick_place_episode(rng, T=90):
    a = np.zeros((T, 7))
    segs = np.repeat(rng.normal(size=(T // 10, 3)), 10, axis=0)
    a[: len(segs), :3] = segs + 0.2 * rng.normal(size=(len(segs), 3))
    a[: len(segs), 3:6] = np.repeat(rng.normal(size=(T // 10, 3)) * 0.05, 10, axis=0)
    t_p, t_r = int(rng.integers(15, 35)), int(rng.integers(50, 75))
    a[t_p:t_r, 6] = 1.0
    return a


def test_ground_truth_heads_score_100_percent_on_every_axis():
    rng = np.random.default_rng(0)
    src = ArraySource([pick_place_episode(rng) for _ in range(6)])
    res = run_dataset_diagnostic(src, GroundTruthPredictor(src, chunk_size=8), progress=False)
    for axis in AXES:
        s = res.axes[axis]
        assert s.frames > 0, axis
        assert s.action_accuracy == 1.0 and s.language_accuracy == 1.0 and s.alignment == 1.0, (axis, s)
    assert res.axes["grasp"].frames == 6 * 30  # three stages x 10 frames per episode
    assert res.excluded["task_completion"] == 0


class RandomPredictor(GroundTruthPredictor):
    def action_chunks(self, ep, frames):
        return np.random.default_rng(ep).normal(size=(len(frames), self.chunk_size, 7))

    def answers(self, ep, frames, axis):
        return np.random.default_rng(ep + 100).integers(0, 2, size=len(frames))


def test_random_heads_score_low_and_episode_without_transition_is_excluded():
    rng = np.random.default_rng(1)
    eps = [pick_place_episode(rng) for _ in range(5)]
    eps.append(np.zeros((40, 7)))  # no gripper transition, no motion
    src = ArraySource(eps)
    res = run_dataset_diagnostic(src, RandomPredictor(src), progress=False)
    assert res.axes["direction"].action_accuracy < 0.4
    assert res.excluded["task_completion"] == 1 and res.excluded["grasp"] == 1


def test_score_axis_alignment_counts_agreement_even_when_wrong():
    truth = np.array([0, 1, 2, 3])
    act = np.array([0, 2, 2, 5])
    lang = np.array([0, 2, NO_LABEL, 4])
    s = score_axis("direction", truth, act, lang)
    assert s.action_accuracy == 0.5 and s.language_accuracy == 0.25
    assert s.alignment == 0.5  # frames 0 (both right) and 1 (both wrong)
    assert s.both_correct == 0.25 and s.language_unparsed == 0.25


def test_pearson_and_its_undefined_cases():
    c = pearson([0.1, 0.5, 0.9, 0.7], [0, 1, 1, 1])
    assert c.r == pytest.approx(np.corrcoef([0.1, 0.5, 0.9, 0.7], [0, 1, 1, 1])[0, 1])
    none = pearson([0.1, 0.5, 0.9], [1, 1, 1])
    assert none.r is None and "success is the same" in none.note
    assert pearson([0.3], [1]).r is None


class ScriptedInner:
    chunk_size = 8

    def __init__(self, direction):
        self.direction = np.asarray(direction, float)

    def reset(self):
        pass

    def act_chunk(self, obs):
        c = np.zeros((8, 7))
        c[:, :3] = self.direction
        return c


def test_rollout_wrapper_records_per_episode_and_summarises():
    pol = DiagnosticPolicy(ScriptedInner([0, 0, 1.0]), ask=lambda obs: "up" if obs % 2 else "left",
                           truth=lambda obs: np.tile([0, 0, 1.0, 0, 0, 0, 0], (8, 1)))
    succ = []
    for ep in range(3):
        pol.reset()
        for step in range(4):
            pol.act_chunk(step if ep else 1)  # episode 0: always 'up' (aligned), others half
        succ.append(ep == 0)
    res = summarize_rollouts(pol.episodes, succ)
    assert [r.alignment for r in res.rollouts] == [1.0, 0.5, 0.5]
    assert res.overall.action_accuracy == 1.0
    assert res.overall.alignment == pytest.approx(8 / 12)
    assert res.correlation.r == pytest.approx(1.0)
    with pytest.raises(ValueError, match="success flags"):
        summarize_rollouts(pol.episodes, [True])


def test_action_head_timeline_for_per_step_policies():
    # chunks of length 1 (a per-step policy): orientation falls back to the next W first actions
    a = np.zeros((20, 7))
    a[:, 5] = np.radians(3) / 0.5
    head = action_head_labels(a[:, None, :])
    assert (head["orientation"][:14] == 5).all() and (head["orientation"][14:] == NO_LABEL).all()


@pytest.mark.slow  # MuJoCo rollouts with a tiny VLA
def test_rollout_diagnostic_through_the_harness_with_expert_truth():
    """A real tiny VLA in the embedded world: per-rollout records, expert ground truth, guarded r."""
    from functools import partial

    import torch

    from anchoralign.analysis.diagnostic import run_rollout_diagnostic
    from anchoralign.analysis.loading import LoadedModel
    from anchoralign.data.normalize import NormStats
    from anchoralign.models.backbones.factory import tiny_vlm
    from anchoralign.models.heads import BridgeAttentionHead
    from anchoralign.models.policy import VLAPolicy
    from anchoralign.models.rollout import VLARolloutPolicy

    torch.manual_seed(0)
    bb = tiny_vlm(pretrained=False, lora={"enabled": True, "r": 4, "alpha": 8}, seed=0)
    pol = VLAPolicy(bb, partial(BridgeAttentionHead, chunk_size=8, hidden_dim=32), num_action_queries=4,
                    finetune="lora").eval()
    stats = NormStats(-np.ones(7), np.ones(7), -np.ones(8), np.ones(8))
    model = LoadedModel("tiny", pol, stats, rollout=VLARolloutPolicy(pol, stats, {"image_size": 64}), path="memory")
    res, recs = run_rollout_diagnostic(model, "tabletop", episodes=2, max_steps=8, language_probe="align_head",
                                       progress=False)
    assert len(res.rollouts) == len(recs) == 2
    assert all(r.steps == 1 for r in res.rollouts)  # 8 steps: one chunk of 8 executed open-loop
    assert res.overall.action_accuracy is not None  # the expert gave a direction at the first step
    assert res.success_rate == 0.0 and res.correlation.r is None and "undefined" in res.correlation.note
