"""`python analyze.py analysis=report dir=MULTIRUN_DIR`: the grid's results report with the claims table.

Reads a multirun of ``sweeps/paper.yaml`` (any multirun works; missing measurements show as "–"
and their claims as "not measured") through ``analysis/aggregate.py`` and writes ``report.md``,
one PNG per figure, ``report.json`` (every number the report prints, with the job directories it
came from) and the same figures and per-arm means to TensorBoard (``tb/``), into the analysis run
directory and, with ``write_to_dir``, into ``<dir>/report/``:

- success per arm and suite (mean ± std over seeds, n), and per perturbation axis;
- held-out VQA accuracy before/after finetuning and the retention curve per arm;
- text-token CKA per layer per arm; probe R² per layer per arm;
- the language-action diagnostic: dataset alignment, rollout alignment and Pearson r, and a
  scatter of alignment against success (one point per run);
- the cost per arm: each run's measured wall seconds per training step and, given
  ``train_cost=PATH`` (``python -m anchoralign.benchmarks.train_cost ... out=PATH``), that benchmark;
- the wall time the grid took, per run and part;
- last, the claims table (``analysis/claims.py``, whose docstring defines "holds" / "not shown").
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anchoralign.analysis.aggregate import Aggregate, ArmStats, Stat, aggregate
from anchoralign.analysis.claims import ARM_LABELS, PAPER_CLAIMS, Claim, claims_markdown, fmt_stat, judge_all
from anchoralign.analysis.report import json_clean
from anchoralign.training.head_warmup import warmup_seconds

SUITES = (  # (column, metric)
    ("tabletop (clean)", "eval/tabletop/pooled"),
    ("tabletop_pro (axis mean)", "eval/tabletop_pro/axis_mean"),
    ("tabletop_plus (axis mean)", "eval/tabletop_plus/axis_mean"),
    ("tabletop_plus (pooled)", "eval/tabletop_plus/pooled"),
    ("tabletop_semantic held-out target", "eval/tabletop_semantic/per_axis/heldout_target/success_rate"),
    ("tabletop_semantic clutter", "eval/tabletop_semantic/per_axis/clutter/success_rate"),
)
COST = "cost/s_per_step"


def _order(arms: Sequence[ArmStats]) -> list[ArmStats]:
    rank = {a: i for i, a in enumerate(ARM_LABELS)}
    return sorted(arms, key=lambda a: (rank.get(a.arm, len(rank)), a.arm))


def _label(arm: str) -> str:
    return f"{ARM_LABELS[arm]} (`{arm}`)" if arm in ARM_LABELS else f"`{arm}`"


def _stat(values: list[float]) -> Stat | None:
    if not values:
        return None
    return Stat(mean=float(np.mean(values)), std=float(np.std(values, ddof=1)) if len(values) > 1 else None,
                n=len(values), values=values)


def _job_metrics(root: Path, arm: ArmStats) -> list[tuple[str, dict]]:
    out = []
    for j in arm.jobs:
        f = root / j / "metrics.json"
        out.append((j, json.loads(f.read_text()) if f.is_file() else {}))
    return out


def add_cost(agg: Aggregate) -> None:
    """``cost/s_per_step`` per arm: each run's finetuning wall time / its steps ((time_s.train - its head
    warm-up's seconds) / global_step). The warm-up is left out because one run of a grid computes it and the
    others load it (cotrain_ki's first seed would otherwise count ~2,000 s of warm-up as ~7 s a step).
    A run resumed from a checkpoint counts its last process's seconds over the steps that process trained
    (`steps_trained`); one that resumed at its final step trained none and gives no figure. A record written
    before `steps_trained` was (2026-12-22) counts `global_step`, so a resumed one of those reads low."""
    root = Path(agg.dir)
    for arm in agg.arms:
        vals = []
        for _, m in _job_metrics(root, arm):
            t, n = (m.get("time_s") or {}).get("train"), m.get("steps_trained", m.get("global_step"))
            if t is not None and n:
                vals.append((float(t) - warmup_seconds(m.get("head_warmup") or {})) / float(n))
        s = _stat(vals)
        if s is not None:
            arm.metrics[COST] = s
    if COST not in agg.metric_names:
        agg.metric_names.append(COST)


# ----------------------------------------------------------------------------- tables
def _table(arms: Sequence[ArmStats], cols: Sequence[tuple[str, str]], pct: bool = True) -> str:
    header = "| arm | " + " | ".join(c for c, _ in cols) + " |"
    lines = [header, "|---|" + "---:|" * len(cols)]
    for a in arms:
        lines.append(f"| {_label(a.arm)} | " + " | ".join(fmt_stat(a.metrics.get(m), pct) for _, m in cols) + " |")
    return "\n".join(lines)


def _per_axis_cols(agg: Aggregate) -> list[tuple[str, str]]:
    cols = []
    for m in agg.metric_names:
        parts = m.split("/")
        if len(parts) == 5 and parts[0] == "eval" and parts[2] == "per_axis" and parts[4] == "success_rate":
            cols.append((f"{parts[1]} {parts[3]}", m))
    return cols


def _layer_cols(agg: Aggregate, prefix: str) -> list[tuple[str, str]]:
    return [(m.rsplit("/", 1)[1], m) for m in agg.metric_names if m.startswith(prefix + "/L")]


# ----------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _bars(arms: Sequence[ArmStats], cols: Sequence[tuple[str, str]], ylabel: str, title: str):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(cols) + 2), 3.8))
    width = 0.8 / max(1, len(arms))
    x = np.arange(len(cols))
    for i, a in enumerate(arms):
        means = [a.metrics[m].mean if m in a.metrics else np.nan for _, m in cols]
        errs = [(a.metrics[m].std or 0.0) if m in a.metrics else 0.0 for _, m in cols]
        ax.bar(x + i * width, means, width, yerr=errs, capsize=2, label=ARM_LABELS.get(a.arm, a.arm))
    ax.set_xticks(x + width * (len(arms) - 1) / 2)
    ax.set_xticklabels([c for c, _ in cols], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    return fig


def _layer_figure(arms: Sequence[ArmStats], agg: Aggregate, prefix: str, ylabel: str, title: str, ylim=None):
    cols = _layer_cols(agg, prefix)
    if not cols:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    xs = np.arange(1, len(cols) + 1)
    for a in arms:
        if not any(m in a.metrics for _, m in cols):
            continue
        mean = np.array([a.metrics[m].mean if m in a.metrics else np.nan for _, m in cols])
        std = np.array([(a.metrics[m].std or 0.0) if m in a.metrics else 0.0 for _, m in cols])
        ax.plot(xs, mean, marker="o", label=ARM_LABELS.get(a.arm, a.arm))
        ax.fill_between(xs, mean - std, mean + std, alpha=0.15)
    ax.set_xlabel("decoder layer")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if ylim:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def vqa_curves(root: Path, arms: Sequence[ArmStats]) -> dict[str, dict[str, list[float]]]:
    """Per arm: the steps every seed scored at, and mean/std of VQA accuracy there."""
    out = {}
    for a in arms:
        curves = [{int(e["step"]): float(e["accuracy"]) for e in m.get("vqa_curve") or []}
                  for _, m in _job_metrics(root, a)]
        curves = [c for c in curves if c]
        if not curves:
            continue
        steps = sorted(set.intersection(*(set(c) for c in curves)))
        vals = np.array([[c[s] for s in steps] for c in curves])
        out[a.arm] = {"step": steps, "mean": vals.mean(0).tolist(),
                      "std": (vals.std(0, ddof=1) if len(curves) > 1 else np.zeros(len(steps))).tolist(),
                      "n": len(curves)}
    return out


def _vqa_figure(curves: dict[str, dict[str, list[float]]]):
    if not curves:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for arm, c in curves.items():
        m, s = np.array(c["mean"]), np.array(c["std"])
        ax.plot(c["step"], m, marker="o", label=f"{ARM_LABELS.get(arm, arm)} (n={c['n']})")
        ax.fill_between(c["step"], m - s, m + s, alpha=0.15)
    ax.set_xlabel("finetuning step")
    ax.set_ylabel("held-out VQA accuracy")
    ax.set_title("VQA retention during finetuning")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def alignment_points(root: Path, arms: Sequence[ArmStats]) -> dict[str, list[dict[str, Any]]]:
    """One point per run: rollout alignment and success on the alignment benchmark."""
    out: dict[str, list[dict[str, Any]]] = {}
    for a in arms:
        for job, m in _job_metrics(root, a):
            ra = (m.get("paper") or {}).get("rollout_alignment") or {}
            if ra.get("alignment_mean") is not None and ra.get("success") is not None:
                out.setdefault(a.arm, []).append({"job": job, "alignment": ra["alignment_mean"],
                                                  "success": ra["success"], "benchmark": ra.get("benchmark")})
    return out


def _alignment_figure(points: dict[str, list[dict[str, Any]]]):
    if not points:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    for arm, ps in points.items():
        ax.scatter([p["alignment"] for p in ps], [p["success"] for p in ps], label=ARM_LABELS.get(arm, arm), alpha=0.8)
    bench = next(iter(points.values()))[0]["benchmark"]
    ax.set_xlabel(f"rollout alignment ({bench})")
    ax.set_ylabel(f"success ({bench})")
    ax.set_xlim(-0.05, 1.05)
    ax.set_ylim(-0.05, 1.05)
    ax.set_title("Language-action alignment vs success (one point per run)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- wall time
def wall_times(root: Path, arms: Sequence[ArmStats]) -> dict[str, Any]:
    """Measured wall seconds per run and per part (training, each suite, each analysis)."""
    rows = []
    for a in arms:
        for job, m in _job_metrics(root, a):
            t = dict(m.get("time_s") or {})
            parts = dict((m.get("paper") or {}).get("wall_s") or {})
            rolls = (m.get("paper") or {}).get("rollouts") or {}
            rows.append({"arm": a.arm, "job": job, "steps": m.get("global_step"), "data_s": t.get("data"),
                         "train_s": t.get("train"), "total_s": t.get("total"), "parts": parts,
                         "episodes": {k: v.get("episodes") for k, v in rolls.items()},
                         "env_steps": {k: v.get("env_steps") for k, v in rolls.items()}})
    total = sum(r["total_s"] or 0.0 for r in rows)
    return {"runs": rows, "sum_total_s": total}


def _wall_markdown(w: dict[str, Any]) -> str:
    rows = w["runs"]
    if not rows:
        return "No run has finished yet."
    parts = sorted({p for r in rows for p in r["parts"]})
    lines = ["| run | steps | train s | " + " | ".join(f"{p} s" for p in parts) + " | total s |",
             "|---|---:|---:|" + "---:|" * len(parts) + "---:|"]
    for r in rows:
        cells = [f"{r['parts'][p]:.0f}" if p in r["parts"] else "–" for p in parts]
        lines.append(f"| {r['job']} | {r['steps']} | {r['train_s'] or 0:.0f} | " + " | ".join(cells)
                     + f" | {r['total_s'] or 0:.0f} |")
    per_ep = []
    for p in parts:
        if not p.startswith("eval/"):
            continue
        b = p.split("/", 1)[1]
        secs = sum(r["parts"].get(p, 0.0) for r in rows)
        steps = sum(r["env_steps"].get(b) or 0 for r in rows)
        eps = sum(r["episodes"].get(b) or 0 for r in rows)
        if steps and eps:
            per_ep.append(f"`{b}`: {secs / eps:.2f} s per episode, {1000 * secs / steps:.1f} ms per env step "
                          f"({eps} episodes, {steps} env steps)")
    out = "\n".join(lines) + f"\n\nSum of the runs' wall times: {w['sum_total_s']:.0f} s ({w['sum_total_s'] / 3600:.2f} h)."
    if per_ep:
        out += " Rollout cost, all runs together (workers included): " + "; ".join(per_ep) + "."
    return out


# ----------------------------------------------------------------------------- train_cost
def _train_cost_markdown(path: str | Path) -> str:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"train_cost={path}: no such file; write one with "
                                "`python -m anchoralign.benchmarks.train_cost out=PATH` or leave train_cost=null")
    res = json.loads(p.read_text())
    arms = res.get("arms")
    if not isinstance(arms, dict) or not arms:
        raise ValueError(f"train_cost={path} has no 'arms' mapping; is it a train_cost benchmark result?")
    lines = [f"From `{p}` (backbone {res.get('backbone')}, batch {res.get('batch_size')}, {res.get('steps')} timed "
             f"rounds, device {res.get('device')}):", "",
             "| arm | median s/step | ratio vs BC | paired ratio | extra memory vs BC (MB) |", "|---|---:|---:|---:|---:|"]
    for name, a in arms.items():
        lines.append(f"| {name} | {a.get('s_per_step_median', float('nan')):.3f} | {a.get('ratio_vs_bc', float('nan')):.2f} "
                     f"| {a.get('ratio_vs_bc_paired', float('nan')):.2f} | {a.get('extra_mem_vs_bc_mb', float('nan')):.0f} |")
    return "\n".join(lines)


def warmups(root: Path, arms: Sequence[ArmStats]) -> dict[str, Any]:
    """Which head warm-up each run started from (metrics.json `head_warmup.store_entry`, the warm-start
    store's entry): runs that share one differ only in finetuning, so their spread leaves the warm-up out."""
    runs = {job: Path(str(e)).name for a in arms for job, m in _job_metrics(root, a)
            if (e := (m.get("head_warmup") or {}).get("store_entry"))}
    shared: dict[str, list[str]] = {}
    for job, entry in runs.items():
        shared.setdefault(entry, []).append(job)
    return {"runs": runs, "entries": {e: sorted(jobs) for e, jobs in sorted(shared.items())}}


def _warmup_markdown(w: dict[str, Any], n_runs: int) -> str:
    entries = w["entries"]
    if not entries:
        return ("No run names its head warm-up (no warm-start store, or none warmed up): each run's spread "
                "includes its own warm-up.")
    lines = [f"{len(w['runs'])} of {n_runs} runs came from {len(entries)} head warm-up(s). Runs that share a warm-up "
             "start finetuning from the same head, so their spread over seeds is finetuning's alone (LoRA's A, batch "
             "order, augmentation), not the head's initial draw (`warmup_seed`, conf/train.yaml).", "",
             "| warm-up (store entry) | runs |", "|---|---|"]
    lines += [f"| `{e}` | {', '.join(jobs)} |" for e, jobs in entries.items()]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the report
def build_report(dir: str | Path, claims: Sequence[Claim] = PAPER_CLAIMS, train_cost: str | Path | None = None,
                 title: str | None = None) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """(report markdown, figures {stem: Figure}, data for report.json) of a multirun directory."""
    root = Path(dir)
    agg = aggregate(root, finished_only=True)  # a run still evaluating itself has only some suites
    add_cost(agg)
    arms = _order(agg.arms)
    verdicts = judge_all(claims, agg)
    curves = vqa_curves(root, arms)
    points = alignment_points(root, arms)
    wall = wall_times(root, arms)
    warm = warmups(root, arms)
    seeds = sorted({s for a in arms for s in a.seeds})
    md = [f"# {title or 'Results of the paper grid'}", "",
          f"Multirun: `{root}`; {sum(len(a.jobs) for a in arms)} finished runs in {len(arms)} arms, seeds "
          f"{', '.join(seeds)}. Every number is mean ± sample std over seeds (ddof = 1) with n = seeds; success "
          "rates and accuracies in %. Job directories per arm are listed under Sources.", ""]
    if agg.missing:
        md += [f"Not finished (no metrics.json yet): {', '.join(agg.missing)}.", ""]
    md += ["## Success per arm and suite", "", _table(arms, SUITES), ""]
    axis_cols = _per_axis_cols(agg)
    if axis_cols:
        md += ["### Per perturbation axis (pooled over levels)", "", _table(arms, axis_cols), ""]
    md += ["## Held-out VQA (forgetting)", "",
           _table(arms, [("before finetuning", "vqa_accuracy_start"), ("after", "vqa_accuracy_final"),
                         ("retention (after / before)", "vqa_retention_final")]), ""]
    cka_cols = _layer_cols(agg, "paper/cka/per_layer")
    md += ["## Text-token CKA vs the pretrained VLM", "",
           _table(arms, [("mean over layers", "paper/cka/mean"), ("last layer", "paper/cka/last_layer"), *cka_cols],
                  pct=False), ""]
    md += ["## Linear probes", "",
           _table(arms, [("peak action R²", "paper/probes/peak_r2"),
                         *_layer_cols(agg, "paper/probes/r2_per_layer")], pct=False), ""]
    md += ["## Language-action diagnostic", "",
           _table(arms, [("dataset direction alignment", "paper/diagnostic/direction/alignment"),
                         ("rollout alignment", "paper/rollout_alignment/alignment_mean"),
                         ("rollout success", "paper/rollout_alignment/success")]), "",
           _table(arms, [("Pearson r (per-rollout alignment, success)", "paper/rollout_alignment/pearson_r")],
                  pct=False), "",
           "Dataset alignment: the language reading and the action head name the same direction on dataset "
           "frames. Rollout alignment: the same agreement on the chunks the policy executed, averaged per "
           "rollout, then over rollouts; r correlates it with rollout success (undefined when every rollout "
           "has the same outcome).", ""]
    md += ["## Cost per arm", "", _table(arms, [("wall s per training step (runs)", COST)], pct=False), "",
           "Measured in the grid's own runs ((time_s.train − the run's head warm-up) / global_step: the run that "
           "computes a shared warm-up would otherwise count it as finetuning) on a machine shared with other jobs; a "
           "resumed run counts only its last process.", ""]
    if train_cost:
        md += [_train_cost_markdown(train_cost), ""]
    md += ["## Wall time", "", _wall_markdown(wall), ""]
    md += ["## Head warm-ups", "", _warmup_markdown(warm, sum(len(a.jobs) for a in arms)), ""]
    md += ["## Sources", "", "| arm | seeds | job directories |", "|---|---|---|"]
    md += [f"| {_label(a.arm)} | {', '.join(a.seeds)} | {', '.join(a.jobs)} |" for a in arms]
    md += ["", "## Claims", "",
           "Rule (`analysis/claims.py`): with d the difference of the two arms' means and S the sum of their "
           "sample stds over seeds, `A > B` **holds** if d > S, **does not hold** if −d > S, and is **not shown** "
           "if |d| ≤ S (the mean ± std bars overlap) or an arm has fewer than 2 seeds; `A ≈ B` holds if |d| ≤ S; "
           "a threshold claim compares one arm's mean ± std with the threshold. **not measured**: the grid lacks "
           "the arm or the metric.", "", claims_markdown(verdicts), ""]
    figs = {"success_per_suite": _bars(arms, SUITES, "success rate", "Success per suite (mean ± std over seeds)"),
            "vqa_retention": _vqa_figure(curves),
            "cka_per_layer": _layer_figure(arms, agg, "paper/cka/per_layer", "text-token CKA",
                                           "Layer-wise language preservation", (0, 1.05)),
            "probe_r2_per_layer": _layer_figure(arms, agg, "paper/probes/r2_per_layer", "action probe R² (held-out)",
                                                "Action decodability"),
            "alignment_vs_success": _alignment_figure(points)}
    if axis_cols:
        figs["success_per_axis"] = _bars(arms, axis_cols, "success rate", "Success per perturbation axis")
    if any(COST in a.metrics for a in arms):
        plt = _plt()
        fig, ax = plt.subplots(figsize=(5.5, 3.2))
        with_cost = [a for a in arms if COST in a.metrics]
        ax.bar(range(len(with_cost)), [a.metrics[COST].mean for a in with_cost],
               yerr=[a.metrics[COST].std or 0.0 for a in with_cost], capsize=3)
        ax.set_xticks(range(len(with_cost)))
        ax.set_xticklabels([ARM_LABELS.get(a.arm, a.arm) for a in with_cost], rotation=20, ha="right", fontsize=8)
        ax.set_ylabel("wall s per training step")
        ax.set_title("Training cost per arm (grid runs)")
        fig.tight_layout()
        figs["cost_per_arm"] = fig
    figs = {k: v for k, v in figs.items() if v is not None}
    md.insert(4, "Figures: " + ", ".join(f"`{k}.png`" for k in figs) + ".\n")
    data = {"dir": str(root), "aggregate": agg.to_dict(), "vqa_curves": curves, "alignment_points": points,
            "wall": wall, "warmups": warm, "claims": [{"claim": v.claim.text, "metric": v.claim.metric, "a": v.claim.a,
                                      "b": v.claim.b, "kind": v.claim.kind, "threshold": v.claim.threshold,
                                      "paper": v.claim.paper, "verdict": v.verdict, "diff": v.diff,
                                      "spread": v.spread, "reason": v.reason} for v in verdicts]}
    return "\n".join(md), figs, data


def write_report(md: str, figs: dict[str, Any], data: dict[str, Any], out: Path, tensorboard: bool = True) -> None:
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(md.rstrip() + "\n")
    (out / "report.json").write_text(json.dumps(json_clean(data), indent=2, default=str) + "\n")
    for stem, fig in figs.items():
        fig.savefig(out / f"{stem}.png", dpi=120, bbox_inches="tight")
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(str(out / "tb")) as w:
            for stem, fig in figs.items():
                w.add_figure(f"report/{stem}", fig, 0, close=False)
            for arm in data["aggregate"]["arms"]:
                for m, s in arm["metrics"].items():
                    if s["mean"] is not None and math.isfinite(s["mean"]):
                        w.add_scalar(f"report/{arm['arm']}/{m}", s["mean"], 0)


def run_report(dir: str | Path | None = None, out_dir: str | Path | None = None, train_cost: str | None = None,
               title: str | None = None, write_to_dir: bool = True, tensorboard: bool = True) -> dict[str, Any]:
    """Entry point of ``analysis=report``: writes into ``out_dir`` and (``write_to_dir``) ``<dir>/report/``."""
    if dir is None:
        raise ValueError("analysis=report needs dir=MULTIRUN_DIR (the sweep dir of `train.py -m +sweep=paper`, "
                         "outputs/paper/<grid_name>)")
    md, figs, data = build_report(dir, train_cost=train_cost, title=title)
    targets = [Path(out_dir)] if out_dir is not None else []
    if write_to_dir or not targets:
        targets.append(Path(dir) / "report")
    try:
        for t in targets:
            write_report(md, figs, data, t, tensorboard)
    finally:
        plt = _plt()
        for f in figs.values():
            plt.close(f)
    print(md)
    print("wrote " + ", ".join(f"{t}/report.md" for t in targets) + f" and {len(figs)} figure(s) each")
    return data
