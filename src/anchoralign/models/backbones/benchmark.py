"""Step time of the tiny VLM backbone: `python -m anchoralign.models.backbones.benchmark [--threads 1 2]`.

Forward + backward of one training step at batch 32 (two 64x64 cameras, the action prompt, Q appended
query embeddings), with LoRA (the finetuning default) and with every weight trainable; prints a table.
"""

from __future__ import annotations

import argparse
import time

import torch

from .lora import LoraSettings, apply_lora
from .tiny import build_tiny_vlm


def step_time(model, batch: int, queries: int, repeats: int = 3) -> tuple[float, int]:
    imgs = torch.rand(batch, 2, 3, 64, 64)
    instr = ["pick up the pink ball and place it on the white plate"] * batch
    q = torch.randn(batch, queries, model.hidden_size, requires_grad=True)
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        out = model(imgs, instr, q)
        loss = sum(h[:, -queries:].pow(2).mean() for h in out.hidden_states)
        loss.backward()
        times.append(time.perf_counter() - t)
        model.zero_grad(set_to_none=True)
    return min(times[1:]), out.final_hidden.shape[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--queries", type=int, nargs="+", default=[8, 16, 64])
    args = ap.parse_args()
    rows = []
    for mode in ("lora r=8", "full"):  # timing does not depend on the weights: random init
        model = build_tiny_vlm()
        if mode != "full":
            apply_lora(model, LoraSettings(enabled=True, r=8, alpha=16))
        model.train()
        for th in args.threads:
            torch.set_num_threads(th)
            for q in args.queries:
                s, t = step_time(model, args.batch, q)
                rows.append((mode, th, q, t, s))
    print(f"{'mode':<10} {'threads':>7} {'Q':>4} {'seq':>5} {'fwd+bwd s':>10}   (batch {args.batch})")
    for mode, th, q, t, s in rows:
        print(f"{mode:<10} {th:>7} {q:>4} {t:>5} {s:>10.3f}")


if __name__ == "__main__":
    main()
