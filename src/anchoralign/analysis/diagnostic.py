"""The language-action diagnostic (paper Sec. "Analysis" and appendices "Language-Action
Diagnostic" and "Quantification of Misalignment").

Two settings, one scoring:

- on a dataset (no rollout): for every axis, the appendix's ground-truth labels, the language
  head's answer to the axis's templated question, and the action head's predicted chunks
  discretised by the same rules (`diagnostic_labels`). Language accuracy, action accuracy and
  alignment (the fraction of frames on which the two heads produce the same label, right or
  wrong) per axis.
- on rollouts: a `DiagnosticPolicy` wraps the rollout policy; at every query it asks the
  language head the direction question on the same observation and discretises the chunk the
  policy returns. Ground truth, when available, is the direction of the scripted expert's
  chunk in the same state. Per-rollout alignment, overall figures, and the Pearson r between
  per-rollout alignment and success ("undefined" when either has zero variance).

Where the language answer comes from (`language_probe`):
- ``generate``: the backbone's greedy answer to the templated question (the paper's probe;
  works for every model, also one never trained with alignment);
- ``align_head``: the direction word with the highest align-head logit W_lm·W_proj·h_pre on
  the instruction prompt, restricted to the six direction tokens (the readout L_align trains;
  direction axis only).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from anchoralign.analysis.diagnostic_labels import (
    AXES, CLASSES, NO_LABEL, LabelRules, action_head_labels, chunk_direction, episode_labels, parse_answer, question)
from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS

LANGUAGE_PROBES = ("generate", "align_head", "none")


# ----------------------------------------------------------------------------- scoring

@dataclass
class AxisScore:
    axis: str
    frames: int
    action_accuracy: float | None
    language_accuracy: float | None
    alignment: float | None  # fraction of frames with language label == action label (right or wrong)
    both_correct: float | None
    language_unparsed: float | None  # fraction of answers that named no label of the axis
    label_distribution: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _frac(mask: np.ndarray) -> float | None:
    return float(mask.mean()) if len(mask) else None


def score_axis(axis: str, truth: np.ndarray, action: np.ndarray, language: np.ndarray | None) -> AxisScore:
    """Accuracies and alignment of one axis; NO_LABEL never counts as a match."""
    truth, action = np.asarray(truth, np.int64), np.asarray(action, np.int64)
    if truth.shape != action.shape:
        raise ValueError(f"{axis}: truth and action labels differ in length ({truth.shape} vs {action.shape})")
    names = CLASSES[axis]
    dist = {names[c]: float((truth == c).mean()) for c in range(len(names))} if len(truth) else {}
    if language is None:
        return AxisScore(axis, len(truth), _frac(action == truth), None, None, None, None, dist)
    lang = np.asarray(language, np.int64)
    if lang.shape != truth.shape:
        raise ValueError(f"{axis}: truth and language labels differ in length ({truth.shape} vs {lang.shape})")
    return AxisScore(
        axis, len(truth), _frac(action == truth), _frac(lang == truth),
        _frac((lang == action) & (lang != NO_LABEL)), _frac((lang == truth) & (action == truth)),
        _frac(lang == NO_LABEL), dist)


@dataclass
class Correlation:
    r: float | None
    n: int
    note: str = ""  # why r is undefined, when it is

    def to_dict(self) -> dict:
        return {"r": self.r, "n": self.n, "note": self.note}


def pearson(x: Sequence[float], y: Sequence[float]) -> Correlation:
    """Pearson r, or r=None with the reason when it is undefined (n < 2 or zero variance)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"pearson: x and y differ in length ({len(x)} vs {len(y)})")
    n = len(x)
    if n < 2:
        return Correlation(None, n, f"undefined: needs at least 2 rollouts (got {n})")
    for name, v in (("alignment", x), ("success", y)):
        if np.ptp(v) == 0:
            return Correlation(None, n, f"undefined: {name} is the same ({v[0]:g}) for every rollout")
    return Correlation(float(np.corrcoef(x, y)[0, 1]), n)


# ----------------------------------------------------------------------------- dataset setting

class FramePredictor(Protocol):
    """What the dataset diagnostic reads from a model, frame by frame of one episode."""

    def action_chunks(self, ep: int, frames: np.ndarray) -> np.ndarray:
        """``[n, K, 7]`` de-normalised (project convention) chunks predicted at `frames`."""
        ...

    def answers(self, ep: int, frames: np.ndarray, axis: str) -> np.ndarray:
        """``[n]`` class ids (NO_LABEL when unparseable) of the language head's answers."""
        ...


class GroundTruthPredictor:
    """The data itself as both heads: chunks are the recorded future actions (edge repeated,
    as the training chunks) and answers are the ground-truth labels. A sanity check of the
    pipeline: its action accuracy, language accuracy and alignment must all be 100%."""

    def __init__(self, source, chunk_size: int = 8, rules: LabelRules = LabelRules()):
        self.source, self.chunk_size, self.rules = source, int(chunk_size), rules
        self._labels: dict[int, dict] = {}

    def action_chunks(self, ep: int, frames: np.ndarray) -> np.ndarray:
        a = np.asarray(self.source.actions(ep), np.float64)
        idx = np.minimum(np.asarray(frames)[:, None] + np.arange(self.chunk_size)[None], len(a) - 1)
        return a[idx]

    def answers(self, ep: int, frames: np.ndarray, axis: str) -> np.ndarray:
        if ep not in self._labels:
            self._labels[ep] = episode_labels(self.source.actions(ep), self.rules, ep)
        lab = self._labels[ep][axis]
        table = dict(zip(lab.frames.tolist(), lab.labels.tolist()))
        return np.asarray([table.get(int(f), NO_LABEL) for f in frames], np.int64)


@dataclass
class DatasetDiagnostic:
    axes: dict[str, AxisScore]
    episodes: int
    excluded: dict[str, int]  # episodes excluded per axis (no transition, no pick-and-place, ...)
    language_probe: str
    rules: dict

    def to_dict(self) -> dict:
        return {"axes": {k: v.to_dict() for k, v in self.axes.items()}, "episodes": self.episodes,
                "excluded_episodes": self.excluded, "language_probe": self.language_probe, "rules": self.rules}


def run_dataset_diagnostic(source, predictor: FramePredictor, rules: LabelRules = LabelRules(),
                           episodes: Sequence[int] | None = None, axes: Sequence[str] = AXES,
                           max_frames_per_axis: int | None = 20, language: bool = True, seed: int = 0,
                           language_probe: str = "generate", progress: bool = True) -> DatasetDiagnostic:
    """Score `predictor` on `episodes` of `source` (default all) for every axis in `axes`.

    The action head runs on every frame of an episode (task completion reads the episode's
    predicted gripper timeline); the language head only on the kept frames, at most
    `max_frames_per_axis` per axis and episode (seeded subsample; None keeps all; grasp keeps
    its own 3 stages × 10 frames).
    """
    bad = [a for a in axes if a not in AXES]
    if bad:
        raise ValueError(f"unknown diagnostic axes {bad}; choose from {AXES}")
    eps = list(range(source.num_episodes)) if episodes is None else [int(e) for e in episodes]
    if not eps:
        raise ValueError("the dataset diagnostic got no episodes")
    acc = {a: {"truth": [], "action": [], "language": []} for a in axes}
    excluded = {a: 0 for a in axes}
    for ep in tqdm(eps, desc="diagnostic episodes", disable=not progress):
        labels = episode_labels(source.actions(ep), rules, ep)
        T = source.episode_length(ep)
        head = action_head_labels(predictor.action_chunks(ep, np.arange(T)), rules)
        rng = np.random.default_rng([seed, ep])
        for axis in axes:
            lab = labels[axis]
            if lab.excluded:
                excluded[axis] += 1
            keep = np.arange(len(lab))
            # grasp frames are already the appendix's seeded 3 x 10 sample; other axes are subsampled
            if axis != "grasp" and max_frames_per_axis is not None and len(keep) > max_frames_per_axis:
                keep = np.sort(rng.choice(keep, size=max_frames_per_axis, replace=False))
            if not len(keep):
                continue
            frames = lab.frames[keep]
            acc[axis]["truth"].append(lab.labels[keep])
            acc[axis]["action"].append(head[axis][frames])
            if language:
                acc[axis]["language"].append(np.asarray(predictor.answers(ep, frames, axis), np.int64))
    scores = {}
    for axis in axes:
        cat = lambda k: np.concatenate(acc[axis][k]) if acc[axis][k] else np.zeros(0, np.int64)  # noqa: E731
        scores[axis] = score_axis(axis, cat("truth"), cat("action"), cat("language") if language else None)
    return DatasetDiagnostic(scores, len(eps), excluded, language_probe if language else "none", asdict(rules))


# ----------------------------------------------------------------------------- a trained policy

def direction_token_ids(backbone) -> list[int]:
    """Vocabulary ids of the six direction words (each must be a single token)."""
    return [int(backbone.token_id(w)) for w in DIRECTION_WORDS]


class PolicyFramePredictor:
    """A `VLAPolicy` (models/policy.py) on dataset frames, de-normalised with its stats.

    Frames go through the same `ChunkDataset` the training used (no augmentation), so the
    images, instruction and normalised proprio are exactly what the policy was trained on.
    """

    def __init__(self, policy, norm_stats, source, language_probe: str = "generate", batch_size: int = 32,
                 image_size: int | None = None, max_new_tokens: int = 8, device: str = "cpu",
                 crop_area: float | None = None, questions: dict[str, str] | None = None):
        from anchoralign.data.chunking import ChunkDataset

        if language_probe not in LANGUAGE_PROBES:
            raise ValueError(f"language_probe must be one of {LANGUAGE_PROBES} (got '{language_probe}')")
        self.policy = policy.eval().to(device)
        self.stats, self.source = norm_stats, source
        self.language_probe, self.batch_size, self.max_new_tokens, self.device = (
            language_probe, int(batch_size), int(max_new_tokens), device)
        self._data = ChunkDataset(source, norm_stats, policy.chunk_size, image_size=image_size)
        self._offset = np.concatenate([[0], np.cumsum([source.episode_length(e) for e in range(source.num_episodes)])])
        self._dir_ids = direction_token_ids(policy.backbone) if language_probe == "align_head" else None
        self.crop_area = crop_area
        self.questions = dict(questions or {})

    def _batches(self, ep: int, frames: np.ndarray):
        from anchoralign.analysis.loading import eval_view
        from anchoralign.data.schema import collate

        for i in range(0, len(frames), self.batch_size):
            sel = frames[i: i + self.batch_size]
            b = collate([self._data[int(self._offset[ep] + f)] for f in sel])
            yield sel, eval_view(b, self.crop_area).to(self.device)

    @torch.no_grad()
    def _episode_grounding(self, ep: int) -> torch.Tensor | None:
        """The locator's reading of the episode's first frame, for a policy that acts on it all episode
        (models/grounding.py, read_at: first), as in its rollouts; None otherwise."""
        if not getattr(self.policy, "reads_locator_once", False):
            return None
        _, b = next(self._batches(ep, np.zeros(1, np.int64)))
        return self.policy.encode(b.images, b.instructions, b.proprio)[1].grounding

    @torch.no_grad()
    def action_chunks(self, ep: int, frames: np.ndarray) -> np.ndarray:
        frames = np.asarray(frames)
        g = self._episode_grounding(ep)
        # a refining locator's answer at a frame depends on the frames before it, as in a rollout: every
        # frame from 0 is read in order (models.grounding.episode_answers), then the asked ones are kept
        refine = bool(getattr(self.policy, "refines_locator", False)) and len(frames) > 0
        run = np.arange(int(frames.max()) + 1) if refine else frames
        raw = torch.as_tensor(np.asarray(self.source.states(ep), np.float32)) if refine else None
        out, read = [], []
        for sel, b in self._batches(ep, run):
            first = None if g is None else g.expand(len(b.instructions), -1)
            if not refine:
                pred = self.policy.predict_actions(b.images, b.instructions, b.proprio, first)
                out.append(self.stats.unnormalize_action(pred.float().cpu().numpy()))
            else:
                o, ctx, _ = self.policy.encode(b.images, b.instructions, b.proprio, grounding=first)
                read.append((sel, b, ctx, self.policy.read_offset(o, ctx)))
        if refine:  # the answers frame by frame, by the rule the warm-up's table and rollouts use
            from anchoralign.models.grounding import episode_answers

            off = torch.cat([r[3] for r in read]).cpu()
            table = episode_answers(g.cpu(), torch.zeros(len(run), dtype=torch.long), torch.as_tensor(run), off,
                                    raw[run, :3], raw[run, 3:6], self.policy.locator.cfg)[0]
            for sel, b, ctx, _ in read:
                answers = table[torch.as_tensor(sel)].to(b.proprio.device)
                pred = self.policy.action_head.predict(self.policy.with_grounding(ctx, b.proprio, answers))
                out.append(self.stats.unnormalize_action(pred.float().cpu().numpy()))
        chunks = np.concatenate(out).astype(np.float64)
        return chunks[frames] if refine else chunks

    @torch.no_grad()
    def answers(self, ep: int, frames: np.ndarray, axis: str) -> np.ndarray:
        out = []
        task = self.source.instruction(ep)
        for sel, b in self._batches(ep, np.asarray(frames)):
            if self.language_probe == "align_head":
                if axis != "direction":
                    raise ValueError("language_probe=align_head reads direction words only; "
                                     "use analysis.axes=[direction] or language_probe=generate")
                logits = self.policy.predict_direction(b.images, b.instructions, b.proprio)
                out.append(logits[:, self._dir_ids].argmax(-1).cpu().numpy())
            else:
                texts = self.policy.backbone.generate(b.images, [question(axis, task, self.questions)] * len(sel),
                                                      max_new_tokens=self.max_new_tokens)
                out.append(np.asarray([parse_answer(axis, t) for t in texts], np.int64))
        return np.concatenate(out).astype(np.int64)


# ----------------------------------------------------------------------------- rollout setting

@dataclass
class StepRecord:
    language: int  # direction id from the language head (NO_LABEL: unparseable)
    action: int  # direction id of the policy's chunk
    truth: int = NO_LABEL  # direction id of the expert's chunk in the same state (NO_LABEL: unknown/stationary)


@dataclass
class RolloutScore:
    steps: int
    alignment: float | None
    language_accuracy: float | None
    action_accuracy: float | None
    success: bool | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def score_rollout(steps: Sequence[StepRecord], success: bool | None = None) -> RolloutScore:
    lang = np.asarray([s.language for s in steps], np.int64)
    act = np.asarray([s.action for s in steps], np.int64)
    truth = np.asarray([s.truth for s in steps], np.int64)
    known = truth != NO_LABEL
    return RolloutScore(
        steps=len(steps), alignment=_frac((lang == act) & (lang != NO_LABEL)),
        language_accuracy=_frac(lang[known] == truth[known]), action_accuracy=_frac(act[known] == truth[known]),
        success=success)


@dataclass
class RolloutDiagnostic:
    rollouts: list[RolloutScore]
    overall: AxisScore  # pooled over every queried step of every rollout
    success_rate: float
    mean_alignment: float | None  # mean of the per-rollout alignments
    correlation: Correlation  # Pearson r(per-rollout alignment, success)

    def to_dict(self) -> dict:
        return {"rollouts": [r.to_dict() for r in self.rollouts], "overall": self.overall.to_dict(),
                "success_rate": self.success_rate, "mean_alignment": self.mean_alignment,
                "pearson_alignment_success": self.correlation.to_dict()}


def summarize_rollouts(records: Sequence[Sequence[StepRecord]], successes: Sequence[bool]) -> RolloutDiagnostic:
    if len(records) != len(successes):
        raise ValueError(f"{len(records)} rollouts recorded but {len(successes)} success flags given")
    if not records:
        raise ValueError("no rollouts to summarise")
    per = [score_rollout(r, bool(s)) for r, s in zip(records, successes)]
    flat = [s for r in records for s in r]
    truth = np.asarray([s.truth for s in flat], np.int64)
    overall = score_axis("direction", truth, np.asarray([s.action for s in flat], np.int64),
                         np.asarray([s.language for s in flat], np.int64))
    # accuracy only where a ground truth exists; alignment over every step
    known = truth != NO_LABEL
    overall.action_accuracy = _frac(np.asarray([s.action for s in flat])[known] == truth[known])
    overall.language_accuracy = _frac(np.asarray([s.language for s in flat])[known] == truth[known])
    scored = [(r.alignment, r.success) for r in per if r.alignment is not None]
    corr = pearson([a for a, _ in scored], [float(s) for _, s in scored])
    return RolloutDiagnostic(
        rollouts=per, overall=overall, success_rate=float(np.mean([bool(s) for s in successes])),
        mean_alignment=float(np.mean([a for a, _ in scored])) if scored else None, correlation=corr)


class DiagnosticPolicy:
    """Wraps a `RolloutPolicy`; records, at every chunk query, both heads' direction labels.

    ask(obs) -> answer text (or a direction id) from the language head on the same observation;
    truth(obs) -> a ground-truth ``[K, 7]`` chunk (e.g. the scripted expert's), or None.
    Episode boundaries are the `reset()` calls the runner makes; queries before the first
    reset (a runner's validation call) are not recorded. `episodes` may be shared between
    wrappers (a runner rebuilds its policy after a crashed episode).
    """

    def __init__(self, inner, ask: Callable[[object], str | int], truth: Callable[[object], np.ndarray | None] | None = None,
                 rules: LabelRules = LabelRules(), episodes: list | None = None, on_reset: Callable[[], None] | None = None):
        self.inner, self.ask, self.truth, self.rules = inner, ask, truth, rules
        self.chunk_size = inner.chunk_size
        self.episodes: list[list[StepRecord]] = [] if episodes is None else episodes
        self._active = False
        self._last: tuple[object, int] | None = None
        self.on_reset = on_reset

    def reset(self) -> None:
        self.inner.reset()
        if self.on_reset is not None:
            self.on_reset()
        self.episodes.append([])
        self._active = True

    def diagnose(self, obs) -> int | None:
        """The language head's direction id for `obs` (the runner's alignment hook); reuses the
        answer computed in `act_chunk` for the same observation."""
        if self._last is not None and self._last[0] is obs:
            v = self._last[1]
        else:
            said = self.ask(obs)
            v = said if isinstance(said, (int, np.integer)) else parse_answer("direction", str(said))
        return None if v == NO_LABEL else int(v)

    def normalize_actions(self, chunk):
        return self.inner.normalize_actions(chunk) if hasattr(self.inner, "normalize_actions") else chunk

    def act_chunk(self, obs) -> np.ndarray:
        chunk = np.asarray(self.inner.act_chunk(obs))
        said = self.ask(obs)
        lang = said if isinstance(said, (int, np.integer)) else parse_answer("direction", str(said))
        self._last = (obs, int(lang))
        if not self._active:
            return chunk
        gt = NO_LABEL
        if self.truth is not None:
            ref = self.truth(obs)
            if ref is not None:
                ref = np.asarray(ref, np.float64)
                # a (near-)stationary expert step has no direction: the magnitude filter μ
                moving = np.linalg.norm(ref[: self.rules.consistency_k + 1, :3].mean(0)) * self.rules.translation_unit
                if moving >= self.rules.direction_mu:
                    gt = chunk_direction(ref, self.rules)
        self.episodes[-1].append(StepRecord(int(lang), chunk_direction(chunk, self.rules), int(gt)))
        return chunk

    def episode_alignment(self, i: int = -1) -> float | None:
        return score_rollout(self.episodes[i]).alignment if self.episodes else None



# ----------------------------------------------------------------------------- rollouts through the harness

class ObservationLanguageHead:
    """The language head of a loaded model asked about an env `Observation` (direction axis).

    Observations go through the rollout policy's own preprocessing (cameras, size, eval crop),
    so the language head sees exactly what the action head sees.
    """

    def __init__(self, model, language_probe: str = "generate", max_new_tokens: int = 8,
                 questions: dict[str, str] | None = None):
        self.questions = dict(questions or {})
        if language_probe not in ("generate", "align_head"):
            raise ValueError(f"on rollouts language_probe must be generate | align_head (got '{language_probe}')")
        if model.rollout is None:
            raise ValueError(f"model {model.name} was not loaded as a rollout policy; load it from a checkpoint")
        self.model, self.probe, self.max_new_tokens = model, language_probe, int(max_new_tokens)

    @torch.no_grad()
    def __call__(self, obs) -> int:
        ro = self.model.rollout
        if self.probe == "align_head":
            v = ro.diagnose(obs)  # argmax of W_lm W_proj h_pre over the six direction tokens
            return NO_LABEL if v is None else int(v)
        images, _, _ = ro._inputs(obs)
        text = self.model.backbone.generate(images, [question("direction", obs.instruction, self.questions)],
                                            max_new_tokens=self.max_new_tokens)[0]
        return parse_answer("direction", text)


class ExpertTruth:
    """The scripted expert's chunk in the policy's state: the rollout ground truth.

    The expert is a phase machine whose step budgets count env steps; it is queried once per
    policy query, so after each query its phase clock is advanced by the env steps the policy
    will execute before the next one (`steps_per_query`).
    """

    def __init__(self, env, steps_per_query: int):
        self.expert = env.make_expert()
        self.steps_per_query = max(1, int(steps_per_query))

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, obs) -> np.ndarray:
        chunk = np.asarray(self.expert.act_chunk(obs), np.float64)
        if hasattr(self.expert, "phase_steps"):
            self.expert.phase_steps += self.steps_per_query - 1
        return chunk


class DiagnosticFactory:
    """`f(env) -> DiagnosticPolicy` for the harness's runner; all wrappers share one record list."""

    def __init__(self, inner_factory, language_head: Callable, rules: LabelRules, expert_truth: bool,
                 steps_per_query: int):
        self.inner_factory, self.language_head, self.rules = inner_factory, language_head, rules
        self.expert_truth, self.steps_per_query = expert_truth, steps_per_query
        self.episodes: list[list[StepRecord]] = []
        self.name = getattr(inner_factory, "name", "policy")

    def __call__(self, env) -> DiagnosticPolicy:
        inner = self.inner_factory(env)
        truth = ExpertTruth(env, min(self.steps_per_query, inner.chunk_size)) if (
            self.expert_truth and hasattr(env, "make_expert")) else None
        return DiagnosticPolicy(inner, self.language_head, truth, self.rules, episodes=self.episodes,
                                on_reset=truth.reset if truth is not None else None)


def run_rollout_diagnostic(model, benchmark, episodes: int = 10, rules: LabelRules = LabelRules(),
                           language_probe: str = "generate", replan_every: int | None = None,
                           max_steps: int | None = None, expert_truth: bool = True,
                           progress: bool = True, questions: dict[str, str] | None = None,
                           max_new_tokens: int = 8) -> tuple[RolloutDiagnostic, list]:
    """Roll `model` out on `benchmark` (one worker, so the records stay in this process)."""
    from anchoralign.evaluation.benchmarks import load_benchmark
    from anchoralign.evaluation.reference_policies import make_factory
    from anchoralign.evaluation.runner import RolloutConfig, episode_specs, run_specs

    bench = load_benchmark(benchmark, episodes)
    bench.check_requirements()
    head = ObservationLanguageHead(model, language_probe, max_new_tokens, questions)
    ro = model.rollout  # returns its whole chunk; the runner executes `replan_every` of it (None: all)
    steps = int(ro.chunk_size) if replan_every is None else min(int(replan_every), int(ro.chunk_size))
    factory = DiagnosticFactory(make_factory(ro), head, rules, expert_truth, steps)
    specs = episode_specs(bench)
    outs = run_specs(bench, factory, specs, RolloutConfig(replan_every=replan_every, max_steps=max_steps),
                     workers=1, progress=progress)
    recs, successes, kept, ptr = [], [], [], 0
    for i, o in enumerate(outs):
        missing = len(outs) - i > len(factory.episodes) - ptr
        if o.record.error is not None and o.record.steps == 0 and missing:
            continue  # crashed before its reset(): no record of its own
        if ptr >= len(factory.episodes):
            break
        recs.append(factory.episodes[ptr])
        successes.append(bool(o.record.success))
        kept.append(o.record)
        ptr += 1
    return summarize_rollouts(recs, successes), kept


def _rules_from(cfg_rules) -> LabelRules:
    return LabelRules(**dict(cfg_rules or {}))


def run(out_dir, ckpt, device: str = "cpu", data=None, seed: int = 0, mode: str = "dataset", episodes: str = "all",
        max_episodes: int | None = 10, max_frames_per_axis: int | None = 10, axes: Sequence[str] = AXES,
        language_probe: str = "generate", rules=None, batch_size: int = 16, max_new_tokens: int = 8,
        benchmark: str = "tabletop", rollout_episodes: int = 10, replan_every: int | None = None,
        max_steps: int | None = None, expert_truth: bool = True, questions=None, name: str = "diagnostic", **_):
    """`analysis=diagnostic`: mode = dataset | rollout | both; ckpt=ground_truth runs the
    data-as-both-heads sanity check on the dataset (every figure must be 100%)."""
    from anchoralign.analysis.loading import data_config_for, load_models, open_source, select_episodes
    from anchoralign.analysis.report import AnalysisResult, fmt, markdown_table

    if mode not in ("dataset", "rollout", "both"):
        raise ValueError(f"analysis.mode must be dataset | rollout | both (got '{mode}')")
    axes = list(axes)
    r = _rules_from(rules)
    questions = {str(k): str(v) for k, v in dict(questions or {}).items() if v}
    gt_only = isinstance(ckpt, str) and ckpt == "ground_truth"
    if gt_only and mode != "dataset":
        raise ValueError("ckpt=ground_truth is the dataset sanity check; use analysis.mode=dataset")
    models = [] if gt_only else load_models(ckpt, device)
    data_out: dict = {"analysis": name, "mode": mode, "language_probe": language_probe, "models": {},
                      "questions": {a: question(a, "{task}", questions) for a in AXES}}
    md = [f"# Language-action diagnostic (language probe: {language_probe})\n"]
    scalars: dict[str, float] = {}
    if mode in ("dataset", "both"):
        source, dm = open_source(data_config_for(models, data))
        eps = select_episodes(source, episodes, max_episodes, seed, dm)
        predictors = ([("ground_truth", GroundTruthPredictor(source, 8, r))] if gt_only else
                      [(m.name, PolicyFramePredictor(m.policy, m.norm_stats, source, language_probe, batch_size,
                                                     dm.image_size, max_new_tokens, device, m.crop_area, questions))
                       for m in models])
        rows = []
        for mname, pred in predictors:
            use_axes = ["direction"] if language_probe == "align_head" else axes
            res = run_dataset_diagnostic(source, pred, r, eps, use_axes, max_frames_per_axis,
                                         language_probe != "none", seed, language_probe)
            data_out["models"].setdefault(mname, {})["dataset"] = res.to_dict()
            for ax, sc in res.axes.items():
                rows.append([mname, ax, sc.frames, fmt(sc.alignment, pct=True), fmt(sc.language_accuracy, pct=True),
                             fmt(sc.action_accuracy, pct=True), fmt(sc.both_correct, pct=True),
                             fmt(sc.language_unparsed, pct=True)])
                for k in ("alignment", "language_accuracy", "action_accuracy"):
                    v = getattr(sc, k)
                    if v is not None:
                        scalars[f"diagnostic/{mname}/dataset/{ax}/{k}"] = v
        md += [f"## On the dataset ({len(eps)} episodes)\n",
               markdown_table(["model", "axis", "frames", "alignment (%)", "language acc (%)", "action acc (%)",
                               "both correct (%)", "answer unparsed (%)"], rows), ""]
    if mode in ("rollout", "both"):
        rows = []
        for m in models:
            res, recs = run_rollout_diagnostic(m, benchmark, rollout_episodes, r, language_probe, replan_every,
                                               max_steps, expert_truth, questions=questions,
                                               max_new_tokens=max_new_tokens)
            d = res.to_dict()
            d["episodes"] = [{"suite": x.suite, "axis": x.axis, "level": x.level, "episode": x.episode,
                              "success": x.success, "steps": x.steps, "error": x.error} for x in recs]
            data_out["models"].setdefault(m.name, {})["rollout"] = d
            c = res.correlation
            rows.append([m.name, len(res.rollouts), fmt(res.success_rate, pct=True), fmt(res.overall.alignment, pct=True),
                         fmt(res.mean_alignment, pct=True), c.note if c.r is None else f"{c.r:+.2f}",
                         fmt(res.overall.language_accuracy, pct=True), fmt(res.overall.action_accuracy, pct=True)])
            scalars[f"diagnostic/{m.name}/rollout/success"] = res.success_rate
            if res.overall.alignment is not None:
                scalars[f"diagnostic/{m.name}/rollout/alignment"] = res.overall.alignment
            if c.r is not None:
                scalars[f"diagnostic/{m.name}/rollout/pearson_r"] = c.r
        md += [f"## On rollouts ({benchmark}, {rollout_episodes} episodes per cell; ground truth: "
               f"{'scripted expert in the same state' if expert_truth else 'none'})\n",
               markdown_table(["model", "rollouts", "success (%)", "alignment (%)", "mean per-rollout alignment (%)",
                               "Pearson r (alignment, success)", "language acc (%)", "action acc (%)"], rows), ""]
    figs = _diagnostic_figure(data_out)
    return AnalysisResult(name=name, data=data_out, markdown="\n".join(md), scalars=scalars, figures=figs)


def _diagnostic_figure(data_out: dict) -> dict:
    """Grouped bars of alignment / language / action accuracy per axis and model (dataset setting);
    per-rollout alignment against success (rollout setting)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}
    roll = {m: d["rollout"]["rollouts"] for m, d in data_out["models"].items() if "rollout" in d}
    if roll:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        for i, (m, rs) in enumerate(roll.items()):
            xs = [r["alignment"] for r in rs if r["alignment"] is not None]
            ys = [float(r["success"]) + 0.04 * (i - (len(roll) - 1) / 2) for r in rs if r["alignment"] is not None]
            ax.scatter(xs, ys, label=m, alpha=0.7)
        ax.set_xlabel("per-rollout alignment")
        ax.set_yticks([0, 1])
        ax.set_yticklabels(["failure", "success"])
        ax.set_xlim(-0.05, 1.05)
        ax.legend(fontsize=7)
        fig.tight_layout()
        figs["rollout_alignment_vs_success"] = fig
    per = {m: d["dataset"]["axes"] for m, d in data_out["models"].items() if "dataset" in d}
    if not per:
        return figs
    axes = list(next(iter(per.values())).keys())
    metrics = ("alignment", "language_accuracy", "action_accuracy")
    fig, axs = plt.subplots(1, len(axes), figsize=(3.2 * len(axes), 3.2), squeeze=False)
    width = 0.8 / max(1, len(per))
    for j, ax_name in enumerate(axes):
        ax = axs[0, j]
        for i, (m, d) in enumerate(per.items()):
            vals = [d[ax_name][k] if d[ax_name][k] is not None else 0.0 for k in metrics]
            ax.bar(np.arange(len(metrics)) + i * width, vals, width, label=m)
        ax.set_xticks(np.arange(len(metrics)) + width * (len(per) - 1) / 2)
        ax.set_xticklabels(["align", "lang", "action"])
        ax.set_ylim(0, 1.05)
        ax.set_title(ax_name)
    axs[0, 0].legend(fontsize=7)
    fig.tight_layout()
    figs["diagnostic_axes"] = fig
    return figs
