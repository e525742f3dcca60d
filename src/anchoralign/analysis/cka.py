"""Linear Centered Kernel Alignment (paper appendix "Representation Analysis", Eq. linear CKA).

    CKA(X, Y) = ||Ỹᵀ X̃||_F² / (||X̃ᵀ X̃||_F · ||Ỹᵀ Ỹ||_F)

with X̃, Ỹ the column-centred representations (n samples × features). The same number
equals <K, L>_F / (||K||_F ||L||_F) for the centred Gram matrices K = X̃X̃ᵀ, L = ỸỸᵀ
(because ||AᵀB||_F² = tr(AAᵀ BBᵀ) and ||AᵀA||_F = ||AAᵀ||_F), so we compute whichever of
the two forms has the smaller matrices: the feature form when n ≥ d, the n×n Gram form when
n < d. Everything runs in float64; CKA of bf16/fp32 states in fp32 loses digits when
d is large.

`text_token_features` turns one layer's hidden states into the X of the formula: the
text-token states of every evaluation sample, either mean-pooled per sample (n = samples,
the paper's "X ∈ R^{n×d} across n evaluation samples") or stacked token by token.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

POOLINGS = ("mean", "tokens")


def _as_2d_float64(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
    if t.ndim != 2:
        raise ValueError(f"{name} must be a 2-D [n, features] matrix (got shape {tuple(t.shape)})")
    t = t.detach().to("cpu", torch.float64)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} has non-finite values (NaN/inf); check the model's hidden states")
    return t


def linear_cka(x, y) -> float:
    """Linear CKA between two representations of the same n samples (rows paired).

    x: ``[n, p]``, y: ``[n, q]`` (numpy or torch; p and q may differ). Returns a float in [0, 1].
    Raises ValueError if the shapes do not pair up, n < 2, or either representation is
    constant over the samples (CKA is undefined: 0/0).
    """
    X = _as_2d_float64(x, "x")
    Y = _as_2d_float64(y, "y")
    n = X.shape[0]
    if Y.shape[0] != n:
        raise ValueError(f"x and y must have the same number of rows (samples): {n} vs {Y.shape[0]}")
    if n < 2:
        raise ValueError(f"CKA needs at least 2 samples (got {n})")
    X = X - X.mean(dim=0, keepdim=True)
    Y = Y - Y.mean(dim=0, keepdim=True)
    if n < max(X.shape[1], Y.shape[1]):
        K = X @ X.T
        L = Y @ Y.T
        num = (K * L).sum()
        den = torch.linalg.matrix_norm(K) * torch.linalg.matrix_norm(L)
    else:
        num = torch.linalg.matrix_norm(Y.T @ X) ** 2
        den = torch.linalg.matrix_norm(X.T @ X) * torch.linalg.matrix_norm(Y.T @ Y)
    if den <= 0 or not torch.isfinite(den):
        raise ValueError(
            "CKA is undefined: one representation is constant across the samples "
            "(zero variance after centring); use more varied evaluation samples")
    return float((num / den).clamp(0.0, 1.0))


def text_token_features(hidden: torch.Tensor, text_mask: torch.Tensor, pool: str = "mean") -> torch.Tensor:
    """One layer's text-token states as an [n, d] matrix.

    hidden: ``[B, T, d]``; text_mask: ``[B, T]`` bool. ``pool="mean"`` averages each sample's
    text tokens (n = B); ``pool="tokens"`` stacks every text token of every sample (n = sum of
    the mask). Both models of a comparison see the same prompts, so token rows pair up.
    """
    if pool not in POOLINGS:
        raise ValueError(f"unknown CKA pooling '{pool}'; choose one of {POOLINGS}")
    if hidden.ndim != 3 or text_mask.shape != hidden.shape[:2]:
        raise ValueError(
            f"hidden must be [B, T, d] and text_mask [B, T] (got {tuple(hidden.shape)} and {tuple(text_mask.shape)})")
    m = text_mask.bool()
    if (m.sum(dim=1) == 0).any():
        raise ValueError("a sample has no text tokens in text_mask; the backbone's masks are wrong")
    h = hidden.detach().float()
    if pool == "tokens":
        return h[m]
    w = m.to(h.dtype).unsqueeze(-1)
    return (h * w).sum(dim=1) / w.sum(dim=1)


@dataclass
class LayerwiseCKA:
    """Per-layer CKA between two models (layer index 1..L as in the paper's plots)."""

    values: list[float]
    pool: str
    num_rows: int
    extra: dict = field(default_factory=dict)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values))

    @property
    def last(self) -> float:
        return float(self.values[-1])

    def to_dict(self) -> dict:
        return {"per_layer": [float(v) for v in self.values], "mean": self.mean, "last_layer": self.last,
                "pool": self.pool, "num_rows": self.num_rows, **self.extra}


class FeatureAccumulator:
    """Collects per-layer text-token features batch by batch for two models at once."""

    def __init__(self, pool: str = "mean"):
        if pool not in POOLINGS:
            raise ValueError(f"unknown CKA pooling '{pool}'; choose one of {POOLINGS}")
        self.pool = pool
        self._a: list[list[torch.Tensor]] | None = None
        self._b: list[list[torch.Tensor]] | None = None

    def add(self, hidden_a: Sequence[torch.Tensor], mask_a: torch.Tensor,
            hidden_b: Sequence[torch.Tensor], mask_b: torch.Tensor) -> None:
        if len(hidden_a) != len(hidden_b):
            raise ValueError(
                f"the two models have different numbers of decoder layers ({len(hidden_a)} vs {len(hidden_b)}); "
                "CKA per layer needs the same architecture (compare a finetuned backbone with its own pretrained VLM)")
        if not torch.equal(mask_a.bool().cpu(), mask_b.bool().cpu()):
            raise ValueError("the two models' text masks differ on the same inputs; they must share the tokenizer/prompt")
        if self._a is None:
            self._a = [[] for _ in hidden_a]
            self._b = [[] for _ in hidden_b]
        for i, (ha, hb) in enumerate(zip(hidden_a, hidden_b)):
            self._a[i].append(text_token_features(ha, mask_a, self.pool).double().cpu())
            self._b[i].append(text_token_features(hb, mask_b, self.pool).double().cpu())

    def result(self) -> LayerwiseCKA:
        if self._a is None:
            raise ValueError("no batches were added; the evaluation set is empty")
        vals = [linear_cka(torch.cat(a), torch.cat(b)) for a, b in zip(self._a, self._b)]
        return LayerwiseCKA(values=vals, pool=self.pool, num_rows=int(sum(t.shape[0] for t in self._a[0])))


# ----------------------------------------------------------------------------- analyze.py analysis=cka

@torch.no_grad()
def layerwise_cka(model_a, model_b, batches, pool: str = "mean") -> LayerwiseCKA:
    """CKA per decoder layer between two backbones' text-token states on the same batches."""
    acc = FeatureAccumulator(pool)
    for b in batches:
        oa = model_a(b.images, b.instructions)
        ob = model_b(b.images, b.instructions)
        acc.add(oa.hidden_states, oa.text_mask, ob.hidden_states, ob.text_mask)
    return acc.result()


def run(out_dir, ckpt, device: str = "cpu", data=None, seed: int = 0, episodes: str = "all",
        max_episodes: int | None = 20, frames_per_episode: int | None = 8, batch_size: int = 16,
        pool: str = "mean", random_baseline: bool = True, name: str = "cka", **_):
    """Text-token CKA per layer between each checkpoint's backbone and its pretrained VLM."""
    from anchoralign.analysis.loading import (
        build_eval_set, data_config_for, load_models, open_source, pretrained_reference, random_init_copy,
        select_episodes)
    from anchoralign.analysis.report import AnalysisResult, fmt, layer_plot, markdown_table

    models = load_models(ckpt, device)
    source, dm = open_source(data_config_for(models, data))
    eps = select_episodes(source, episodes, max_episodes, seed, dm)
    per_model, curves, scalars = {}, {}, {}
    random_curve, random_res = None, None
    for m in models:
        ev = build_eval_set(source, m.norm_stats, m.policy.chunk_size, eps, frames_per_episode, seed, dm.image_size,
                            m.crop_area)
        ref, ref_kind = pretrained_reference(m)
        batches = list(ev.batches(batch_size, device))
        res = layerwise_cka(m.backbone, ref, batches, pool)
        res.extra.update(reference=ref_kind, samples=len(ev))
        per_model[m.name] = res.to_dict()
        curves[f"cka/{m.name}"] = res.values
        scalars[f"cka/{m.name}/mean"] = res.mean
        scalars[f"cka/{m.name}/last_layer"] = res.last
        if random_baseline and random_curve is None:
            rnd = random_init_copy(ref if ref_kind == "pretrained" else m.backbone, seed=seed + 1)
            r = layerwise_cka(rnd, ref, batches, pool)
            random_curve, random_res = r.values, r.to_dict()
    if random_res is not None:
        per_model["random_init_vs_pretrained"] = random_res  # the floor, listed last
    header = ["model", "mean CKA", "last layer"] + [f"L{i}" for i in range(1, len(next(iter(curves.values()))) + 1)]
    rows = [[k, fmt(v["mean"]), fmt(v["last_layer"])] + [fmt(x) for x in v["per_layer"]] for k, v in per_model.items()]
    md = (f"# Text-token CKA vs the pretrained VLM (linear CKA, pool={pool})\n\n"
          f"{len(eps)} episodes, up to {frames_per_episode} frames each; reference = the pretrained VLM "
          "(`random_init_vs_pretrained`: a random-init copy, the floor).\n\n" + markdown_table(header, rows))
    series = {k.split("/", 1)[1]: v for k, v in curves.items()}
    if random_curve is not None:
        series["random init"] = random_curve
    fig = layer_plot(series, "text-token CKA", "Layer-wise language preservation", ylim=(0, 1.05))
    return AnalysisResult(name=name, data={"analysis": name, "pool": pool, "episodes": eps, "models": per_model},
                          markdown=md, scalars=scalars, curves=curves, figures={"cka_per_layer": fig})
