"""The paper's claims as checks on a grid's per-seed numbers, with one honest rule for "holds".

Each :class:`Claim` names a metric of ``analysis/aggregate.py`` (a key of the flattened
``metrics.json`` / ``eval/*/results.json``), the arms it compares (experiment names) and the
paper's own figure. :func:`judge` reduces it to a verdict with the **seed-spread rule**:

For a comparison of arm A with arm B on a metric, with per-seed means ``m_A``, ``m_B`` and sample
standard deviations over seeds ``s_A``, ``s_B`` (``ddof = 1``), let ``d = m_A - m_B`` and the
spread ``S = s_A + s_B`` (the two ``mean ± std`` bars touch exactly when ``|d| = S``):

- ``A > B`` (``kind="greater"``): **holds** if ``d > S``; **does not hold** if ``-d > S`` (the
  opposite, outside the spread); otherwise **not shown** (``|d| <= S``: inside the seed spread).
- ``A ≈ B`` (``kind="approx"``): **holds** if ``|d| <= S`` and **does not hold** if ``|d| > S``.
  (Weak evidence by construction: a wide spread makes anything "≈"; the table prints S beside it.)
- ``A > t`` / ``A < t`` against a fixed threshold (``kind="above"|"below"``): the same with
  ``d = m_A - t`` (or ``t - m_A``) and ``S = s_A``.

Either arm with fewer than ``MIN_SEEDS`` seeds (no spread to compare with) is **not shown**, and
an arm or metric missing from the grid is **not measured**. Comparisons allow a relative tolerance of
``1e-9`` (``TOLERANCE``) so that float rounding cannot turn touching bars into a verdict. So a difference counts only when the
``mean ± std`` bars do not overlap, which is what a reader of a ``mean ± std`` table can see.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

from anchoralign.analysis.aggregate import Aggregate, Stat

MIN_SEEDS = 2
TOLERANCE = 1e-9  # relative; |d| within S·(1 + 1e-9) counts as inside the spread

HOLDS = "holds"
NOT_SHOWN = "not shown"
DOES_NOT_HOLD = "does not hold"
NOT_MEASURED = "not measured"
KINDS = ("greater", "approx", "above", "below")

# The grid's arms (conf/experiment/ names) and how the report names them.
ARM_LABELS = {
    "bc_baseline": "BC",
    "frozen_backbone": "frozen",
    "anchor_only": "anchor-only",
    "align_only": "align-only",
    "anchor_align": "full",
    "ablation_shuffle": "Shuffle",
    "ablation_scatter": "Scatter",
    "cotrain": "co-train",
    "cotrain_ki": "co-train + KI",
}


@dataclass(frozen=True)
class Claim:
    text: str  # the claim in words
    paper: str  # the paper's figure(s) and where they are
    metric: str  # an aggregate metric name
    a: str  # arm (experiment name)
    kind: str = "greater"
    b: str | None = None  # the other arm (greater, approx)
    threshold: float | None = None  # above, below
    pct: bool = True  # show as percent

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"claim {self.text!r}: kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind in ("greater", "approx") and self.b is None:
            raise ValueError(f"claim {self.text!r}: kind={self.kind} compares two arms; give b")
        if self.kind in ("above", "below") and self.threshold is None:
            raise ValueError(f"claim {self.text!r}: kind={self.kind} needs a threshold")


@dataclass
class Verdict:
    claim: Claim
    verdict: str
    a: Stat | None
    b: Stat | None
    diff: float | None  # d of the rule (signed so that > 0 supports the claim for greater/above/below)
    spread: float | None  # S of the rule
    reason: str


def judge(claim: Claim, stats: Mapping[str, Mapping[str, Stat]]) -> Verdict:
    """The verdict of one claim; ``stats``: arm -> metric -> Stat (the module's rule)."""
    a = stats.get(claim.a, {}).get(claim.metric)
    b = stats.get(claim.b, {}).get(claim.metric) if claim.b is not None else None
    missing = [arm for arm, s in ((claim.a, a), (claim.b, b)) if arm is not None and s is None]
    if missing:
        return Verdict(claim, NOT_MEASURED, a, b, None, None,
                       f"no {claim.metric} for {', '.join(missing)} in this grid")
    few = [f"{arm} (n={s.n})" for arm, s in ((claim.a, a), (claim.b, b)) if s is not None and s.n < MIN_SEEDS]
    if claim.kind in ("greater", "approx"):
        d = a.mean - b.mean
        spread = (a.std or 0.0) + (b.std or 0.0)
    else:
        d = a.mean - claim.threshold if claim.kind == "above" else claim.threshold - a.mean
        spread = a.std or 0.0
    if few:
        return Verdict(claim, NOT_SHOWN, a, b, d, None, f"fewer than {MIN_SEEDS} seeds: {', '.join(few)}")
    # Bars that touch are inside the spread; the tolerance keeps float rounding (0.8 - 0.6 vs 0.1 + 0.1)
    # from deciding a verdict.
    tol = TOLERANCE * max(1.0, abs(spread))
    if claim.kind == "approx":
        ok = abs(d) <= spread + tol
        return Verdict(claim, HOLDS if ok else DOES_NOT_HOLD, a, b, d, spread,
                       f"d = {d:.4g} {'within' if ok else 'outside'} ±S = {spread:.4g}")
    if d > spread + tol:
        return Verdict(claim, HOLDS, a, b, d, spread, f"d = {d:.4g} > S = {spread:.4g}")
    if -d > spread + tol:
        return Verdict(claim, DOES_NOT_HOLD, a, b, d, spread, f"d = {d:.4g} < -S = {-spread:.4g} (the opposite)")
    return Verdict(claim, NOT_SHOWN, a, b, d, spread, f"d = {d:.4g} within ±S = {spread:.4g} (inside the seed spread)")


def judge_all(claims: Sequence[Claim], agg: Aggregate) -> list[Verdict]:
    stats = {arm.arm: arm.metrics for arm in agg.arms}
    return [judge(c, stats) for c in claims]


def fmt_stat(s: Stat | None, pct: bool) -> str:
    """``mean ± std (n=k)``; percent points when ``pct``."""
    if s is None:
        return "–"
    k = 100.0 if pct else 1.0
    d = 1 if pct else 3
    std = "" if s.std is None else f" ± {k * s.std:.{d}f}"
    return f"{k * s.mean:.{d}f}{std} (n={s.n})"


def _label(arm: str | None) -> str:
    return ARM_LABELS.get(arm or "", arm or "")


def claims_markdown(verdicts: Sequence[Verdict]) -> str:
    """The claims table: | claim | paper's figure | ours (mean ± std, n) | holds here? |."""
    lines = ["| claim | paper's figure | ours (mean ± std, n) | holds here? |", "|---|---|---|---|"]
    for v in verdicts:
        c = v.claim
        if c.kind in ("greater", "approx"):
            ours = f"{_label(c.a)} {fmt_stat(v.a, c.pct)} vs {_label(c.b)} {fmt_stat(v.b, c.pct)}"
        else:
            t = f"{100 * c.threshold:.0f}" if c.pct else f"{c.threshold:g}"
            ours = f"{_label(c.a)} {fmt_stat(v.a, c.pct)} vs {t}"
        if v.spread is None or v.diff is None:
            why = v.reason
        elif c.pct:
            why = f"d = {100 * v.diff:+.1f} pp, S = {100 * v.spread:.1f} pp"
        else:
            why = f"d = {v.diff:+.3f}, S = {v.spread:.3f}"
        lines.append(f"| {c.text} (`{c.metric}`) | {c.paper} | {ours} | **{v.verdict}** ({why}) |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the paper's claims
_PRO = "eval/tabletop_pro/axis_mean"  # LIBERO-PRO "Mean": unweighted mean over the perturbed axes
_PLUS = "eval/tabletop_plus/axis_mean"  # LIBERO-Plus "Mean" over its seven axes
_POS_SWAP = "eval/tabletop_pro/per_axis/position_swap/success_rate"
_ROLLOUT_ALIGN = "paper/rollout_alignment/alignment_mean"  # on the tabletop_pro rollouts (paper_run)

PAPER_CLAIMS: tuple[Claim, ...] = (
    Claim("full > BC on perturbed success (PRO)", "LIBERO-PRO mean 71.9 vs 61.0 (Tab. 1)", _PRO, "anchor_align",
          b="bc_baseline"),
    Claim("full > BC on perturbed success (Plus)", "LIBERO-Plus mean 90.3 vs 85.1 (Tab. 1)", _PLUS, "anchor_align",
          b="bc_baseline"),
    Claim("full > anchor-only (PRO)", "71.9 vs 68.1 (ablation table)", _PRO, "anchor_align", b="anchor_only"),
    Claim("full > align-only (PRO)", "71.9 vs 65.9 (ablation table)", _PRO, "anchor_align", b="align_only"),
    Claim("anchor-only > BC (PRO)", "68.1 vs 61.0 (ablation table)", _PRO, "anchor_only", b="bc_baseline"),
    Claim("align-only > BC (PRO)", "65.9 vs 61.0 (ablation table)", _PRO, "align_only", b="bc_baseline"),
    Claim("full > anchor-only (Plus)", "90.3 vs 87.3 (ablation table)", _PLUS, "anchor_align", b="anchor_only"),
    Claim("full > align-only (Plus)", "90.3 vs 88.6 (ablation table)", _PLUS, "anchor_align", b="align_only"),
    Claim("Shuffle ≈ BC (PRO)", "61.4 vs 61.0 (controls table)", _PRO, "ablation_shuffle", kind="approx",
          b="bc_baseline"),
    Claim("Scatter ≈ BC (PRO)", "63.3 vs 61.0 (controls table)", _PRO, "ablation_scatter", kind="approx",
          b="bc_baseline"),
    Claim("full > Shuffle (PRO)", "71.9 vs 61.4 (controls table)", _PRO, "anchor_align", b="ablation_shuffle"),
    Claim("full > Scatter (PRO)", "71.9 vs 63.3 (controls table)", _PRO, "anchor_align", b="ablation_scatter"),
    Claim("BC > frozen backbone (PRO)", "61.0 vs 43.1 (Tab. 1)", _PRO, "bc_baseline", b="frozen_backbone"),
    Claim("full > BC on position swap", "LIBERO-PRO pos. swap 22.6 vs 2.3 (Tab. 1)",
          _POS_SWAP, "anchor_align", b="bc_baseline"),
    Claim("full > BC on held-out target colour/shape", "pink mug: places 40 %, BC picks the green one in 90 % "
          "(real robot, Fig. real-world c)", "eval/tabletop_semantic/per_axis/heldout_target/success_rate",
          "anchor_align", b="bc_baseline"),
    Claim("BC loses most held-out VQA (retains < 50 %)", "BC loses 94 % of GQA accuracy (Fig. forgetting)",
          "vqa_retention_final", "bc_baseline", kind="below", threshold=0.5),
    Claim("full keeps most held-out VQA (retains > 50 %)", "full retains 70 % (Fig. forgetting)",
          "vqa_retention_final", "anchor_align", kind="above", threshold=0.5),
    Claim("full retains more VQA than BC", "70 % vs 6 % retained (Fig. forgetting)", "vqa_retention_final",
          "anchor_align", b="bc_baseline"),
    Claim("alignment: full > BC (rollouts, PRO)", "78.4 % vs 16.8 % (Tab. alignment)",
          _ROLLOUT_ALIGN, "anchor_align", b="bc_baseline"),
    Claim("alignment predicts success for full (Pearson r > 0)", "r = +0.51 (BC −0.03) (Tab. alignment)",
          "paper/rollout_alignment/pearson_r", "anchor_align", kind="above", threshold=0.0, pct=False),
    Claim("CKA: full > BC (text tokens, mean over layers)", "0.91 vs 0.34 (App. CKA)", "paper/cka/mean",
          "anchor_align", b="bc_baseline", pct=False),
    Claim("CKA: anchor-only > BC", "0.95 average over layers vs BC's collapse (App. layer-wise CKA)",
          "paper/cka/mean", "anchor_only", b="bc_baseline", pct=False),
    Claim("probe R²: full > BC (peak over layers)", "full has the highest R² (0.60 at layer 22) (App. probes)",
          "paper/probes/peak_r2", "anchor_align", b="bc_baseline", pct=False),
    Claim("co-training + KI below BC on perturbed success (Plus)", "57.1 vs 85.1 (Tab. 1)", _PLUS, "bc_baseline",
          b="cotrain_ki"),
    Claim("co-training + KI below BC on perturbed success (PRO)", "43.8 vs 61.0 (Tab. 1)", _PRO, "bc_baseline",
          b="cotrain_ki"),
    Claim("alignment: full > co-training + KI (rollouts, PRO)", "78.4 % vs 14.3 % (Tab. alignment)",
          _ROLLOUT_ALIGN, "anchor_align", b="cotrain_ki"),
    Claim("alignment: full > co-training (rollouts, PRO)", "co-trained VLAs are misaligned: MolmoAct, ChatVLA, "
          "Magma (App. diagnostic table); co-training + KI 14.3 %", _ROLLOUT_ALIGN, "anchor_align", b="cotrain"),
    Claim("full > co-training + KI on position swap", "LIBERO-PRO pos. swap 22.6 vs 0.0 (Tab. 1)",
          _POS_SWAP, "anchor_align", b="cotrain_ki"),
    Claim("full costs less per step than co-training + KI", "1.64 vs 2.50 s/it (App. training cost)",
          "cost/s_per_step", "cotrain_ki", b="anchor_align", pct=False),
)
