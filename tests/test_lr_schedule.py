"""The lr schedule (training/module.py lr_schedule, transformers' schedulers) gives the numbers of the
hand-written LambdaLR it replaced: exactly without warmup and after warmup; during warmup one step later
(transformers ramps from 0 at step 0; the old ramp was (step + 1) / warmup)."""

import math

import pytest
import torch

from anchoralign.training.module import OptimConfig, lr_schedule


def old_factor(step: int, o: OptimConfig, max_steps: int) -> float:
    """The formula configure_optimizers used before (commit 5093f9a), verbatim."""
    warm = max(0, int(o.warmup_steps))
    if warm and step < warm:
        return (step + 1) / warm
    if o.schedule == "cosine" and max_steps > warm:
        p = min(1.0, (step - warm) / max(1, max_steps - warm))
        return o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p))
    return 1.0


def lrs(o: OptimConfig, max_steps: int, n: int) -> list[float]:
    """The lr of each of the first n optimizer steps, two param groups as configure_optimizers builds them."""
    w = [torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))]
    opt = torch.optim.AdamW([{"params": [w[0]], "lr": o.lr}, {"params": [w[1]], "lr": o.lr * o.head_lr_scale}], lr=o.lr)
    sched = lr_schedule(opt, o, max_steps)
    out = []
    for _ in range(n):
        out.append([g["lr"] for g in opt.param_groups])
        opt.step()
        sched.step()
    return out


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
@pytest.mark.parametrize("max_steps", [1, 10, 1500, -1])
def test_without_warmup_the_numbers_are_the_old_ones(schedule, max_steps):
    o = OptimConfig(lr=2e-4, schedule=schedule, warmup_steps=0, min_lr_ratio=0.1, head_lr_scale=3.0)
    n = 12 if max_steps < 0 else min(max_steps + 1, 40)
    for step, (bb, head) in enumerate(lrs(o, max_steps, n)):
        assert bb == pytest.approx(o.lr * old_factor(step, o, max_steps), rel=1e-12, abs=1e-15), step
        assert head == pytest.approx(3.0 * bb, rel=1e-12)
    if schedule == "cosine" and max_steps == 1500:  # spot values: half-way and the end
        assert lrs(o, 1500, 1501)[750][0] == pytest.approx(2e-4 * (0.1 + 0.9 * 0.5), rel=1e-12)
        assert lrs(o, 1500, 1501)[1500][0] == pytest.approx(2e-4 * 0.1, rel=1e-12)


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_with_warmup_the_ramp_is_one_step_later_and_the_rest_unchanged(schedule):
    o = OptimConfig(lr=1e-3, schedule=schedule, warmup_steps=4, min_lr_ratio=0.05)
    got = [g[0] for g in lrs(o, 20, 21)]
    assert got[:5] == pytest.approx([0.0, 2.5e-4, 5e-4, 7.5e-4, 1e-3], rel=1e-12)
    for step in range(1, 4):  # transformers' step s is the old step s - 1
        assert got[step] == pytest.approx(1e-3 * old_factor(step - 1, o, 20), rel=1e-12)
    for step in range(4, 21):
        assert got[step] == pytest.approx(1e-3 * old_factor(step, o, 20), rel=1e-12), step
