"""Linear probes on backbone hidden states (paper appendices "Action Decodability" and
"Direction Understanding in the Backbone").

- Action decodability: at each layer a ridge regression from the mean-pooled hidden state
  to the ground-truth discretised action (256 bins per dimension), scored by the pooled
  R² of the appendix, R² = 1 − Σ‖a − g(f)‖² / Σ‖a − ā‖², over the 7 dimensions together.
- Direction concept: a ridge classifier (one-hot targets, argmax) from the same features to
  the six direction words, scored as accuracy on held-out episodes of the training tasks
  (in-distribution) and on tasks whose instruction never appears in the probe's training
  split (held-out, the paper's "object (OOD)" split).

Choices the paper leaves open, ours: splits are by episode (frames of one episode are
near-duplicates, a frame-level split would leak), features are z-scored with the training
split's statistics, the intercept is not penalised, and the ridge strength λ is chosen
from a log grid on a validation split carved out of the training episodes, then the probe
is refitted on train+validation and scored once on the test split. The reported R² is the
test-split R² (a probe on shuffled targets therefore gives ≈ 0, not the in-sample value).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

NUM_BINS = 256
DEFAULT_LAMBDAS: tuple[float, ...] = tuple(float(x) for x in np.logspace(-3, 5, 17))


# ----------------------------------------------------------------------------- targets

def discretize_actions(actions: np.ndarray, bins: int = NUM_BINS) -> np.ndarray:
    """Bin indices ``[n, 7]`` (as float) of project-convention actions.

    Translation and rotation are in [-1, 1] (OSC_POSE units); the gripper in [0, 1] is mapped
    to [-1, 1] first so every dimension uses the same 256 uniform bins over [-1, 1] (as
    OpenVLA's action tokeniser). Values outside the range fall into the edge bins.
    """
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError(f"actions must be [n, 7] (got shape {a.shape})")
    if bins < 2:
        raise ValueError(f"bins must be >= 2 (got {bins})")
    a = a.copy()
    a[:, 6] = 2.0 * a[:, 6] - 1.0
    idx = np.floor((np.clip(a, -1.0, 1.0) + 1.0) / 2.0 * bins)
    return np.clip(idx, 0, bins - 1)


def pooled_r2(y: np.ndarray, y_hat: np.ndarray) -> float:
    """The appendix's R²: 1 − Σ_i‖y_i − ŷ_i‖² / Σ_i‖y_i − ȳ‖², pooled over dimensions."""
    y = np.asarray(y, dtype=np.float64)
    y_hat = np.asarray(y_hat, dtype=np.float64)
    if y.shape != y_hat.shape:
        raise ValueError(f"targets and predictions differ in shape: {y.shape} vs {y_hat.shape}")
    y2 = y.reshape(len(y), -1)
    sst = float(((y2 - y2.mean(axis=0)) ** 2).sum())
    if sst <= 0:
        raise ValueError("R² is undefined: the targets are constant on this split")
    sse = float(((y2 - y_hat.reshape(len(y), -1)) ** 2).sum())
    return 1.0 - sse / sst


# ----------------------------------------------------------------------------- ridge

@dataclass
class RidgeModel:
    mean: np.ndarray  # feature mean [d]
    scale: np.ndarray  # feature std [d]
    weight: np.ndarray  # [d, k]
    bias: np.ndarray  # [k]
    lam: float

    def predict(self, feats: np.ndarray) -> np.ndarray:
        z = (np.asarray(feats, dtype=np.float64) - self.mean) / self.scale
        return z @ self.weight + self.bias


def _standardise(f: np.ndarray):
    mean = f.mean(axis=0)
    scale = f.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)  # constant features stay 0 after centring
    return mean, scale


def _ridge_path(z: np.ndarray, yc: np.ndarray, lambdas: Sequence[float]) -> list[np.ndarray]:
    """Weights for every λ from one thin SVD of the centred design: W = V diag(s/(s²+λ)) Uᵀ y."""
    u, s, vt = np.linalg.svd(z, full_matrices=False)
    uty = u.T @ yc
    return [vt.T @ ((s / (s ** 2 + lam))[:, None] * uty) for lam in lambdas]


def fit_ridge(feats: np.ndarray, targets: np.ndarray, lam: float) -> RidgeModel:
    f = np.asarray(feats, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    if f.ndim != 2 or len(f) != len(y):
        raise ValueError(f"features [n, d] and targets [n, k] must pair up (got {f.shape} and {y.shape})")
    if lam < 0:
        raise ValueError(f"ridge strength must be >= 0 (got {lam})")
    mean, scale = _standardise(f)
    ym = y.mean(axis=0)
    (w,) = _ridge_path((f - mean) / scale, y - ym, [lam])
    return RidgeModel(mean=mean, scale=scale, weight=w, bias=ym, lam=float(lam))


def select_lambda(f_tr, y_tr, f_val, y_val, lambdas: Sequence[float] = DEFAULT_LAMBDAS, score=None) -> tuple[float, list[float]]:
    """The λ of the grid with the best validation score (default: pooled R², higher is better)."""
    score = score or pooled_r2
    f_tr = np.asarray(f_tr, dtype=np.float64)
    y_tr = np.asarray(y_tr, dtype=np.float64).reshape(len(f_tr), -1)
    mean, scale = _standardise(f_tr)
    ym = y_tr.mean(axis=0)
    zval = (np.asarray(f_val, dtype=np.float64) - mean) / scale
    scores = [float(score(y_val, zval @ w + ym)) for w in _ridge_path((f_tr - mean) / scale, y_tr - ym, lambdas)]
    return float(lambdas[int(np.argmax(scores))]), scores


# ----------------------------------------------------------------------------- splits

@dataclass
class Split:
    train: np.ndarray  # row indices
    val: np.ndarray
    test: np.ndarray


def group_split(groups: np.ndarray, test_frac: float = 0.25, val_frac: float = 0.2, seed: int = 0) -> Split:
    """Split rows by group (episode): whole groups go to train, validation or test."""
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    if len(uniq) < 3:
        raise ValueError(
            f"a probe needs at least 3 episodes to split into train/validation/test (got {len(uniq)}); "
            "use more episodes (analysis.max_episodes)")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(uniq)
    n_test = max(1, int(round(test_frac * len(uniq))))
    n_val = max(1, int(round(val_frac * (len(uniq) - n_test))))
    if n_test + n_val >= len(uniq):
        n_test, n_val = 1, 1
    test_g, val_g = perm[:n_test], perm[n_test:n_test + n_val]
    is_test = np.isin(groups, test_g)
    is_val = np.isin(groups, val_g)
    return Split(train=np.flatnonzero(~is_test & ~is_val), val=np.flatnonzero(is_val), test=np.flatnonzero(is_test))


# ----------------------------------------------------------------------------- probes

@dataclass
class RegressionProbeResult:
    r2_test: float
    r2_train: float
    lam: float
    n_train: int
    n_test: int

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def regression_probe(feats: np.ndarray, targets: np.ndarray, groups: np.ndarray, *, seed: int = 0,
                     test_frac: float = 0.25, val_frac: float = 0.2,
                     lambdas: Sequence[float] = DEFAULT_LAMBDAS, split: Split | None = None) -> RegressionProbeResult:
    """Ridge probe with λ from validation, refitted on train+val, R² on held-out episodes."""
    f = np.asarray(feats, dtype=np.float64)
    y = np.asarray(targets, dtype=np.float64).reshape(len(f), -1)
    sp = split or group_split(groups, test_frac, val_frac, seed)
    lam, _ = select_lambda(f[sp.train], y[sp.train], f[sp.val], y[sp.val], lambdas)
    fit_rows = np.concatenate([sp.train, sp.val])
    model = fit_ridge(f[fit_rows], y[fit_rows], lam)
    return RegressionProbeResult(
        r2_test=pooled_r2(y[sp.test], model.predict(f[sp.test])),
        r2_train=pooled_r2(y[fit_rows], model.predict(f[fit_rows])),
        lam=lam, n_train=len(fit_rows), n_test=len(sp.test))


def _one_hot(labels: np.ndarray, num_classes: int) -> np.ndarray:
    out = np.zeros((len(labels), num_classes))
    out[np.arange(len(labels)), labels] = 1.0
    return out


def _accuracy(y_true: np.ndarray, scores: np.ndarray) -> float:
    return float((scores.argmax(axis=1) == y_true).mean())


@dataclass
class ClassifierProbeResult:
    acc_in_distribution: float
    acc_held_out: float | None  # None when no held-out task exists in the data
    lam: float
    n_train: int
    n_test_id: int
    n_test_ood: int
    held_out_instructions: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def instruction_split(instructions: Sequence[str], groups: np.ndarray, ood_frac: float = 0.25, seed: int = 0,
                      test_frac: float = 0.25, val_frac: float = 0.2) -> tuple[Split, np.ndarray, list[str]]:
    """Held-out tasks (whole instructions) for the OOD split; episode split of the rest for ID.

    Returns (split of the in-distribution rows into train/val/test, OOD row indices, held-out
    instructions). With a single instruction there is no OOD split (empty indices).
    """
    instr = np.asarray(list(instructions), dtype=object)
    uniq = sorted(set(instr.tolist()))
    rng = np.random.default_rng(seed)
    n_ood = int(round(ood_frac * len(uniq))) if len(uniq) >= 2 else 0
    n_ood = min(n_ood, len(uniq) - 1)
    held = sorted(rng.permutation(np.asarray(uniq, dtype=object))[:n_ood].tolist()) if n_ood else []
    is_ood = np.isin(instr, np.asarray(held, dtype=object)) if held else np.zeros(len(instr), bool)
    id_rows = np.flatnonzero(~is_ood)
    sub = group_split(np.asarray(groups)[id_rows], test_frac, val_frac, seed)
    return Split(id_rows[sub.train], id_rows[sub.val], id_rows[sub.test]), np.flatnonzero(is_ood), held


def classifier_probe(feats: np.ndarray, labels: np.ndarray, split: Split, ood_rows: np.ndarray | None = None,
                     num_classes: int = 6, lambdas: Sequence[float] = DEFAULT_LAMBDAS,
                     held_out_instructions: Sequence[str] = ()) -> ClassifierProbeResult:
    """Ridge classifier on one-hot targets; λ by validation accuracy; accuracy on ID and OOD."""
    f = np.asarray(feats, dtype=np.float64)
    y = np.asarray(labels).astype(np.int64)
    if (y < 0).any() or (y >= num_classes).any():
        raise ValueError(f"classifier labels must be in [0, {num_classes}); drop ignored (-100) rows first")
    oh = _one_hot(y, num_classes)
    lam, _ = select_lambda(f[split.train], oh[split.train], f[split.val], y[split.val], lambdas, score=_accuracy)
    fit_rows = np.concatenate([split.train, split.val])
    model = fit_ridge(f[fit_rows], oh[fit_rows], lam)
    ood_rows = np.asarray(ood_rows if ood_rows is not None else [], dtype=np.int64)
    acc_ood = _accuracy(y[ood_rows], model.predict(f[ood_rows])) if len(ood_rows) else None
    return ClassifierProbeResult(
        acc_in_distribution=_accuracy(y[split.test], model.predict(f[split.test])), acc_held_out=acc_ood,
        lam=lam, n_train=len(fit_rows), n_test_id=len(split.test), n_test_ood=len(ood_rows),
        held_out_instructions=list(held_out_instructions))


def mean_pool(hidden, attention_mask) -> np.ndarray:
    """Mean over all non-padding token positions: ``[B, T, d]`` → ``[B, d]`` (float64 numpy)."""
    h = hidden.detach().float()
    m = attention_mask.to(h.dtype).unsqueeze(-1)
    return ((h * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)).double().cpu().numpy()


# ----------------------------------------------------------------------------- analyze.py analysis=probes

@dataclass
class ProbeFeatures:
    layers: list[np.ndarray]  # per decoder layer [n, d], mean-pooled over all (non-padding) positions
    actions: np.ndarray  # [n, 7] the frame's normalised ground-truth action (first of its chunk)
    directions: np.ndarray  # [n] direction class of the chunk (-100: stationary)
    episodes: np.ndarray  # [n]
    instructions: list[str]


def collect_features(forward, eval_set, batch_size: int = 16, device: str = "cpu", tau: float = 0.15) -> ProbeFeatures:
    """`forward(batch) -> BackboneOutput`; one pass over the evaluation set."""
    import torch

    from anchoralign.objectives.labels import direction_labels

    layers: list[list[np.ndarray]] | None = None
    acts, dirs, instr = [], [], []
    with torch.no_grad():
        for b in eval_set.batches(batch_size, device):
            out = forward(b)
            pooled = [mean_pool(h, out.attention_mask) for h in out.hidden_states]
            layers = [[p] for p in pooled] if layers is None else [acc + [p] for acc, p in zip(layers, pooled)]
            acts.append(b.actions[:, 0].double().cpu().numpy())
            dirs.append(direction_labels(b.actions, tau=tau, is_pad=b.action_is_pad).cpu().numpy())
            instr += list(b.instructions)
    if layers is None:
        raise ValueError("the evaluation set is empty")
    return ProbeFeatures([np.concatenate(x) for x in layers], np.concatenate(acts), np.concatenate(dirs),
                         eval_set.episodes.copy(), instr)


def probe_layers(feats: ProbeFeatures, seed: int = 0, bins: int = NUM_BINS, ood_frac: float = 0.25) -> dict:
    """Per-layer action R² and direction-probe accuracy (ID and held-out tasks)."""
    targets = discretize_actions(feats.actions, bins)
    split = group_split(feats.episodes, seed=seed)
    keep = np.flatnonzero(feats.directions >= 0)
    out = {"action_r2": [], "action_r2_train": [], "action_lambda": [], "direction_acc_id": [],
           "direction_acc_held_out": [], "n": len(targets), "n_direction": int(len(keep))}
    dsplit = ood = None
    held: list[str] = []
    if len(np.unique(feats.episodes[keep])) >= 3:
        dsplit, ood, held = instruction_split([feats.instructions[i] for i in keep], feats.episodes[keep],
                                              ood_frac=ood_frac, seed=seed)
    out["held_out_instructions"] = held
    for f in feats.layers:
        r = regression_probe(f, targets, feats.episodes, split=split)
        out["action_r2"].append(r.r2_test)
        out["action_r2_train"].append(r.r2_train)
        out["action_lambda"].append(r.lam)
        if dsplit is not None and len(dsplit.val) and len(dsplit.test):
            c = classifier_probe(f[keep], feats.directions[keep], dsplit, ood, held_out_instructions=held)
            out["direction_acc_id"].append(c.acc_in_distribution)
            out["direction_acc_held_out"].append(c.acc_held_out)
        else:
            out["direction_acc_id"].append(None)
            out["direction_acc_held_out"].append(None)
    return out


def run(out_dir, ckpt, device: str = "cpu", data=None, seed: int = 0, episodes: str = "all",
        max_episodes: int | None = 40, frames_per_episode: int | None = 16, batch_size: int = 16,
        bins: int = NUM_BINS, tau: float = 0.15, ood_frac: float = 0.25, include_pretrained: bool = True,
        name: str = "probes", **_):
    """Ridge probes per layer (action R², direction accuracy) for each checkpoint."""
    from anchoralign.analysis.loading import (
        build_eval_set, data_config_for, load_models, open_source, pretrained_reference, select_episodes)
    from anchoralign.analysis.report import AnalysisResult, fmt, layer_plot, markdown_table

    models = load_models(ckpt, device)
    source, dm = open_source(data_config_for(models, data))
    eps = select_episodes(source, episodes, max_episodes, seed, dm)
    results: dict[str, dict] = {}
    for m in models:
        ev = build_eval_set(source, m.norm_stats, m.policy.chunk_size, eps, frames_per_episode, seed, dm.image_size,
                            m.crop_area)
        pol = m.policy
        feats = collect_features(lambda b: pol.encode(b.images, b.instructions, b.proprio)[0], ev, batch_size, device, tau)
        results[m.name] = probe_layers(feats, seed, bins, ood_frac)
        if include_pretrained and "pretrained VLM" not in results:
            ref, kind = pretrained_reference(m)
            if kind == "pretrained":  # the prefix only: a pretrained VLM has no action queries
                rf = collect_features(lambda b: ref(b.images, b.instructions), ev, batch_size, device, tau)
                results["pretrained VLM"] = probe_layers(rf, seed, bins, ood_frac)
    rows, scalars, curves = [], {}, {}
    for k, r in results.items():
        best = int(np.argmax(r["action_r2"]))
        ids = [x for x in r["direction_acc_id"] if x is not None]
        oods = [x for x in r["direction_acc_held_out"] if x is not None]
        r["peak_r2"], r["peak_r2_layer"] = float(r["action_r2"][best]), best + 1
        r["best_direction_acc_id"] = max(ids) if ids else None
        r["best_direction_acc_held_out"] = max(oods) if oods else None
        rows.append([k, fmt(r["peak_r2"]), str(best + 1), fmt(r["action_r2"][-1]),
                     fmt(r["best_direction_acc_id"], pct=True), fmt(r["best_direction_acc_held_out"], pct=True)])
        curves[f"probes/{k}/action_r2"] = r["action_r2"]
        curves[f"probes/{k}/direction_acc_id"] = [x if x is not None else float("nan") for x in r["direction_acc_id"]]
        scalars[f"probes/{k}/peak_r2"] = r["peak_r2"]
    md = ("# Linear probes on mean-pooled hidden states\n\n"
          f"Action: ridge to the {bins}-bin discretised action, pooled R² on held-out episodes. "
          "Direction: ridge classifier to the six direction words; ID = held-out episodes of the probe's tasks, "
          f"held-out = tasks never in the probe's training split ({', '.join(next(iter(results.values()))['held_out_instructions']) or 'none'}).\n\n"
          + markdown_table(["model", "peak R²", "peak layer", "last-layer R²", "direction acc ID (%)",
                            "direction acc held-out (%)"], rows)
          + "\n\nPer layer R²:\n\n"
          + markdown_table(["model"] + [f"L{i + 1}" for i in range(len(next(iter(results.values()))["action_r2"]))],
                           [[k] + [fmt(x) for x in r["action_r2"]] for k, r in results.items()]))
    figs = {"probe_r2_per_layer": layer_plot({k: r["action_r2"] for k, r in results.items()}, "action probe R² (held-out)",
                                             "Action decodability"),
            "direction_probe_per_layer": layer_plot({k: r["direction_acc_id"] for k, r in results.items()},
                                                    "direction probe accuracy (ID)", "Direction understanding",
                                                    ylim=(0, 1.05))}
    return AnalysisResult(name=name, data={"analysis": name, "episodes": eps, "bins": bins, "models": results},
                          markdown=md, scalars=scalars, curves=curves, figures=figs)
