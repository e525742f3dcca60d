"""A trained policy acting in an env: the `RolloutPolicy` that evaluation drives.

Observation -> float CHW images (the training cameras and size; the centre crop that matches
the training random crop, as VLA-Adapter's eval) + normalised proprio -> normalised chunk ->
de-normalised with the stored NormStats -> gripper thresholded at 0.5 (1 = closed). The whole
chunk is executed open-loop (K actions per query) or only its first `replan_every`.

Loads through `models.artefact.load_policy`: an `export/` folder (portable: rebuilt without the
pretrained weights) or a Lightning `.ckpt` (weights-only unpickling).
"""

from __future__ import annotations

import numpy as np
import torch

from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import ACTION_DIM, CAMERAS
from anchoralign.models.artefact import EXPORT_FILES, PolicyLoadError  # noqa: F401  (re-exported: callers catch it here)
from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS


class VLARolloutPolicy:
    def __init__(self, policy, norm_stats: NormStats | None, meta: dict | None = None, replan_every: int | None = None,
                 gripper_threshold: float = 0.5, device: str = "cpu", name: str = "vla"):
        if norm_stats is None:
            raise PolicyLoadError("the policy has no normalisation stats: it cannot de-normalise its actions; "
                                  "load a checkpoint/export written by train.py (they carry norm_stats)")
        # a VLA policy names its action dim on its head; the no-VLM baseline (models/cnn_policy.py) on itself
        head = getattr(policy, "action_head", None)
        dim = int(getattr(head, "action_dim", None) or getattr(policy, "action_dim", ACTION_DIM))
        if dim != ACTION_DIM:
            raise PolicyLoadError(f"the policy predicts {dim}-D actions; rollouts need {ACTION_DIM}-D "
                                  "[dx, dy, dz, droll, dpitch, dyaw, gripper]")
        self.policy = policy.to(device).eval()
        self.norm_stats = norm_stats
        # the proprio this rollout normalises is read back with the same stats (policy.locator.relative);
        # a policy of another kind (experiments' baselines: predict_actions only) has no such reading
        if callable(getattr(policy, "set_proprio_bounds", None)):
            policy.set_proprio_bounds(norm_stats.proprio_q01, norm_stats.proprio_q99)
        self.meta = dict(meta or {})
        self.device = device
        self.name = name
        self.action_dim = dim
        K = int(policy.chunk_size)
        if replan_every is not None and not 1 <= int(replan_every) <= K:
            raise ValueError(f"replan_every must be in [1, {K}] (the chunk size) or null, got {replan_every}")
        self.execute = K if replan_every is None else int(replan_every)
        self.chunk_size = self.execute  # actions returned per query
        self.full_chunk_size = K
        self.gripper_threshold = float(gripper_threshold)
        n_cams = getattr(policy, "num_cameras", None) or policy.backbone.num_cameras
        self.cameras = tuple(self.meta.get("cameras") or CAMERAS[: int(n_cams)])
        self.image_size = self.meta.get("image_size")
        self.crop_area = self.meta.get("crop_area")
        self._dir_tokens = None
        # A locator read on the episode's first observation (models/grounding.py, read_at: first) is
        # kept here until reset(): the policy acts on that answer for the whole episode. This is the
        # rollout's only episode state (the policy server keeps one per connection).
        self.latch_grounding = bool(getattr(policy, "reads_locator_once", False))
        self.episode_grounding: torch.Tensor | None = None
        # With the wrist refinement (policy.locator.refine_camera) the answer the head acts on moves on from
        # the first one as the wrist camera reads the target near it (models.grounding.refine_answer).
        self.episode_answer: torch.Tensor | None = None
        # (obs, h_pre) of the last act_chunk: the runner asks diagnose(obs) right after act_chunk(obs) on the
        # same observation, and the language reading then costs the align head, not a second backbone pass
        # (measured beside two other jobs, 128 px: act_chunk 40 ms, diagnose 46 ms).
        self._last_pre: tuple[object, torch.Tensor] | None = None
        # The evaluation labels executed chunks with `normalize_actions` when the policy has it, else on
        # the env actions themselves: offer it only when the labels were trained in normalised space.
        if self.meta.get("label_space", "raw") == "normalized":
            self.normalize_actions = self._normalize_actions

    def reset(self) -> None:
        """A new episode: every chunk starts from the current observation, and the locator (if the
        policy reads it at the episode's start) reads the next one."""
        self.episode_grounding = self.episode_answer = None
        self._last_pre = None

    def _encode(self, obs):
        images, instr, proprio = self._inputs(obs)
        current = self.episode_grounding if self.episode_answer is None else self.episode_answer
        out, ctx, h_pre = self.policy.encode(images, instr, proprio, grounding=current)
        if self.latch_grounding and self.episode_grounding is None:
            self.episode_grounding = ctx.grounding
        if getattr(self.policy, "refines_locator", False):
            from anchoralign.models.grounding import refine_answer

            raw = torch.as_tensor(np.asarray(obs.proprio, dtype=np.float32))[None].to(proprio.device)
            self.episode_answer = refine_answer(self.episode_grounding, ctx.grounding, self.policy.read_offset(out, ctx),
                                                raw[:, :3], raw[:, 3:6], self.policy.locator.cfg)
            ctx = self.policy.with_grounding(ctx, proprio, self.episode_answer)
        return out, ctx, h_pre

    # --- observation -> model inputs ---------------------------------------------------------
    def _inputs(self, obs) -> tuple[torch.Tensor, list[str], torch.Tensor]:
        from anchoralign.data.transforms import center_crop_resize, to_float_chw

        missing = [c for c in self.cameras if c not in obs.images]
        if missing:
            raise PolicyLoadError(f"observation lacks cameras {missing} (has {sorted(obs.images)}); the policy was "
                                  f"trained on {list(self.cameras)}")
        images = to_float_chw(obs.images, self.cameras, self.image_size)
        if self.crop_area and float(self.crop_area) < 1:
            images = center_crop_resize(images, float(self.crop_area))
        proprio = torch.as_tensor(self.norm_stats.normalize_proprio(np.asarray(obs.proprio, dtype=np.float32)))
        return images[None].to(self.device), [obs.instruction], proprio[None].float().to(self.device)

    def _env_actions(self, normalised: torch.Tensor) -> np.ndarray:
        a = normalised.float().cpu().numpy()
        a = np.asarray(self.norm_stats.unnormalize_action(a), dtype=np.float32)
        a[:, -1] = (a[:, -1] > self.gripper_threshold).astype(np.float32)
        return a[: self.execute]

    @torch.no_grad()
    def act_chunk(self, obs) -> np.ndarray:
        if not hasattr(self.policy, "encode"):  # a baseline without a VLM (models/cnn_policy.py): inputs -> chunk
            return self._env_actions(self.policy.predict_actions(*self._inputs(obs))[0])
        _, ctx, h_pre = self._encode(obs)
        self._last_pre = (obs, h_pre)  # h_pre does not depend on the locator's answer (VLAPolicy.encode)
        return self._env_actions(self.policy.action_head.predict(ctx)[0])

    def act_and_diagnose(self, obs) -> tuple[np.ndarray, int | None]:
        """`act_chunk(obs)` and `diagnose(obs)` from one backbone pass (the policy server answers both)."""
        return self.act_chunk(obs), self.diagnose(obs)

    def _direction_tokens(self) -> torch.Tensor | None:
        if self._dir_tokens is None and not hasattr(self.policy, "backbone"):  # no language model to ask
            self._dir_tokens = False
        if self._dir_tokens is None:
            try:
                self._dir_tokens = torch.tensor([self.policy.backbone.token_id(w) for w in DIRECTION_WORDS])
            except ValueError:  # the tokenizer lacks a direction word: no language reading
                self._dir_tokens = False
        return self._dir_tokens if self._dir_tokens is not False else None

    def _normalize_actions(self, chunk: np.ndarray) -> np.ndarray:
        """De-normalised env actions -> the normalised space (when the direction labels live there)."""
        return np.asarray(self.norm_stats.normalize_action(np.asarray(chunk, dtype=np.float32)))

    @torch.no_grad()
    def diagnose(self, obs) -> int | None:
        """The language reading of the pre-action state: argmax over the six direction words of
        W_lm·W_proj·h_pre, as a class id in DIRECTION_WORDS order."""
        if self._direction_tokens() is None:
            return None
        if self._last_pre is not None and self._last_pre[0] is obs:  # the state act_chunk(obs) just computed
            logits = self.policy.align_head(self._last_pre[1], self.policy.backbone.lm_head)[0]
        else:
            logits = self.policy.predict_direction(*self._inputs(obs))[0]
        return int(logits[self._dir_tokens.to(logits.device)].argmax())


def load_rollout_policy(path, device: str = "cpu", replan_every: int | None = None, **kw) -> VLARolloutPolicy:
    """A RolloutPolicy from an export folder or a `.ckpt`, through the one loader (models/artefact.py)."""
    from anchoralign.models.artefact import load_policy

    lp = load_policy(path, device=device)
    return VLARolloutPolicy(lp.policy, lp.norm_stats, lp.meta, replan_every=replan_every, device=device,
                            name=str(lp.source), **kw)
