# @package _global_
# The paper's claims, measured: every arm x seeds 0, 1, 2 on the embedded testbed, each run training
# with the default recipe and then evaluating itself (analysis/paper_run.py), then the report:
#   python train.py -m +sweep=paper                                  # outputs/paper/grid/<arm>/seed<k>/
#   python train.py -m +sweep=paper hydra/launcher=slurm             # one SLURM array task per run
#   python analyze.py analysis=report dir=outputs/paper/grid         # report.md + figures + claims table
# Re-running the same command finishes only what is missing: the grid's directory is fixed (not
# timestamped), finished runs are skipped (skip_if_done; training/completion.py), interrupted ones
# resume from their checkpoints/last.ckpt and redo only the evaluation steps not yet done.
# A second grid with other settings needs its own grid_name (a finished run of another training
# config in the same directory is refused, not overwritten).
# Arms: add a conf/experiment/NAME.yaml and its name below (and to analysis/claims.ARM_LABELS for the
# report's short label); tests/test_paper_grid.py checks every listed arm composes.
grid_name: grid
skip_if_done: true
# One head warm-up for the whole grid: every seed starts finetuning from the same head, split and
# warm-up (training/warm_start.py: inert LoRA is keyed as none, so the frozen arm shares it too, and
# KI's stop-gradient and FAST rows, which the warm-up never reads, are left out of the key, so cotrain_ki
# does). That is ~8 warm-ups fewer, the difference between hours
# and a day here; the spread over seeds is then finetuning's alone (LoRA's A, batch order, augmentation),
# which the report says. warmup_seed='${seed}' gives every seed its own warm-up (a cluster's choice).
warmup_seed: 0
eval_at_end: false          # the suites below replace the single end-of-training benchmark
after_train:
  paper:
    _target_: anchoralign.analysis.paper_run.evaluate_run
    # Episodes per cell, sized for the 3 h budget (docs/paper_grid.md, "Sizing"): cells per benchmark
    # are tabletop 1, tabletop_pro 10, tabletop_plus 36, tabletop_semantic 11.
    benchmarks:
      tabletop: 20
      tabletop_pro: 2
      tabletop_plus: 1
      tabletop_semantic: 2
    alignment_benchmark: tabletop_pro   # rollout alignment and its Pearson r with success (paper: LIBERO-PRO)
    workers: 2
    max_steps: null                      # per-episode horizon; null = each benchmark's (200)
    device: cpu
    analyses:
      cka: {max_episodes: 10, frames_per_episode: 8, random_baseline: false}
      probes: {max_episodes: 20, frames_per_episode: 8, include_pretrained: false}
      diagnostic: {mode: dataset, language_probe: align_head, axes: [direction], max_episodes: 10}
hydra:
  sweep:
    dir: outputs/paper/${grid_name}   # under the launch directory (conf/hydra/default.yaml says why not paths.log_dir)
    subdir: ${hydra:runtime.choices.experiment}/seed${seed}
  sweeper:
    params:
      +experiment: bc_baseline,frozen_backbone,anchor_only,align_only,anchor_align,ablation_shuffle,ablation_scatter,cotrain,cotrain_ki
      seed: 0,1,2
