"""trainer=ddp_cpu: 2 gloo processes train the full objective while one rank sees only stationary chunks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _runs import REPO, run, tiny_dataset  # noqa: F401

pytestmark = [pytest.mark.ddp, pytest.mark.subprocess]


def test_ddp_two_gloo_processes_with_an_all_stationary_rank(tmp_path: Path, tiny_dataset: Path) -> None:
    out = tmp_path / "ddp.json"
    # strategy=ddp (find_unused_parameters=False): DDP raises if any trainable parameter of either
    # rank misses its gradient, so this proves L_align stays in the graph on the stationary rank.
    # The fixture fits hand-made chunks through a plain DataLoader: no DataModule whose episodes' first
    # frames the locator could read (read_at=first refuses that, saying so), so it reads every frame.
    run([REPO / "tests" / "fixtures" / "ddp_objective.py", out, tiny_dataset, "+experiment=anchor_align",
         "trainer.strategy=ddp", "trainer.max_steps=3", "data.batch_size=2", "policy.locator.read_at=every",
         "policy.locator.refine_camera=null"], timeout=900)
    res = json.loads(out.read_text())
    assert res["world_size"] == 2 and res["strategy"] == "DDPStrategy" and res["find_unused_parameters"] is False
    assert "lambda_anchor=0.1" in res["objective"] and "lambda_align=0.02" in res["objective"]
    steps = res["steps"]
    assert len(steps) == 3
    expect = [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]  # labelled fraction per rank (fixture's PATTERN)
    for s, lab in zip(steps, expect):
        assert s["labelled"] == lab
        for r in (0, 1):  # L_align is 0 exactly where a rank has no label
            assert (s["loss_align"][r] > 0.1) if lab[r] else (s["loss_align"][r] == 0.0)
        assert s["grad_max_rank_diff"] == 0.0  # all-reduced gradients identical on both ranks
        assert s["param_max_rank_diff"] == 0.0
        assert s["grad_norm"] > 0.0
        # the alignment gradient is nonzero exactly when some rank has a label
        assert (s["align_grad_norm"] > 1e-4) if any(lab) else (s["align_grad_norm"] == 0.0)
