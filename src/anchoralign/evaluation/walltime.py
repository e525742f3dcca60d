"""Wall time per 100 episodes with 1 and W workers (a benchmark script, not a test).

    python -m anchoralign.evaluation.walltime [ckpt=expert] [benchmark=tabletop] [episodes=20] [workers=1,2]

Prints a table; the figure includes worker start-up (env build, imports), as a user sees it.
"""

from __future__ import annotations

import sys
import time


def main(argv: list[str]) -> None:
    args = dict(a.split("=", 1) for a in argv)
    ckpt = args.get("ckpt", "expert")
    bench = args.get("benchmark", "tabletop")
    episodes = int(args.get("episodes", 20))
    workers = [int(w) for w in args.get("workers", "1,2").split(",")]
    from .runner import evaluate

    rows = []
    for w in workers:
        t0 = time.perf_counter()
        res = evaluate(ckpt, bench, episodes=episodes, workers=w, progress=False)
        total = time.perf_counter() - t0
        n = res.summary["episodes"]
        rows.append((w, n, total, 100 * total / n, 100 * res.wall_s / n, res.summary["pooled"]))
    print(f"\n{bench}, ckpt={ckpt}")
    print("| workers | episodes | wall s (total) | s per 100 episodes (total) | s per 100 episodes (rollouts) | success |")
    print("|---:|---:|---:|---:|---:|---:|")
    for w, n, total, per100, per100_roll, sr in rows:
        print(f"| {w} | {n} | {total:.1f} | {per100:.1f} | {per100_roll:.1f} | {sr:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
