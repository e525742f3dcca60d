"""Serving throughput and latency of serve.py's policy server on localhost (prints a table).

    python -m anchoralign.benchmarks.serving [--policy EXPORT] [--clients 1,2,4] [--requests 25]

The server runs in its own process (as `serve.py` does; one inference thread, torch on one thread),
the clients are threads of this process, each with its own connection sending its M requests one
after another (a robot's control loop). Per row: N clients x M requests, requests/s over the row's
wall time, p50/p99 latency per request (send to reply, client side), replies that did not come back
or were malformed ("dropped"), and the largest |served - in-process| action difference over every
reply (each client asks on its own observations; the in-process reference is this process's own
load of the same export). Without --policy it measures the tiny default (conf/train.yaml's
backbone, head and policy nodes: the shipped tiny VLM with LoRA, Bridge Attention, 16 queries), its
head untrained, exported to a temporary folder: the cost per request is that of a trained one.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def default_export(out: Path) -> Path:
    """The embedded default policy (untrained head) as an export, to measure its serving cost."""
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from anchoralign.data.normalize import NormStats
    from anchoralign.models.policy import build_policy
    from anchoralign.training.export import export_policy

    from anchoralign.paths import conf_dir

    conf = conf_dir()
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="train")
    nodes = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("backbone", "action_head", "policy")}
    torch.manual_seed(0)
    policy = build_policy(OmegaConf.create(nodes)).eval()
    stats = NormStats(action_q01=[-1] * 6 + [0], action_q99=[1] * 6 + [1], proprio_q01=[-1] * 8, proprio_q99=[1] * 8,
                      source="benchmark (unit bounds)")
    size = int(cfg.data.get("image_size") or 64) if "data" in cfg else 64
    return export_policy(policy, out, nodes, stats, {"cameras": ["front", "wrist"], "image_size": size})


def _serve(export: str, queue) -> None:
    import torch

    torch.set_num_threads(1)
    from anchoralign.models.rollout import load_rollout_policy
    from anchoralign.serving.server import PolicyServer, ServerConfig

    server = PolicyServer(load_rollout_policy(export), ServerConfig(port=0))
    with server.running() as url:
        queue.put(url)
        queue.get()  # until the parent says stop
    # the with-block stops the server


def observations(n: int, size: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{"observation/images/front": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
             "observation/images/wrist": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
             "observation/state": rng.normal(0, 0.3, 8).astype(np.float32),
             "prompt": "pick up the red mug and place it on the plate"} for _ in range(n)]


def run_row(url: str, clients: int, requests: int, size: int) -> dict:
    from anchoralign.serving.client import PolicyClient

    lat: list[list[float]] = [[] for _ in range(clients)]
    replies: list[list[np.ndarray | None]] = [[] for _ in range(clients)]
    obs = [observations(requests, size, seed=c) for c in range(clients)]
    conns = [PolicyClient(url) for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def client(c: int) -> None:
        barrier.wait()
        for o in obs[c]:
            t0 = time.perf_counter()
            try:
                a = conns[c].infer(o).get("actions")
            except Exception:  # counted as dropped below
                a = None
            lat[c].append(time.perf_counter() - t0)
            replies[c].append(a)

    threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in conns:
        c.close()
    ms = np.asarray([x for row in lat for x in row]) * 1e3
    return {"clients": clients, "requests": requests, "wall_s": wall, "throughput": clients * requests / wall,
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)), "obs": obs,
            "replies": replies}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default=None, help="an export folder (default: the tiny default, untrained head)")
    p.add_argument("--clients", default="1,2,4", help="comma-separated client counts, one row each")
    p.add_argument("--requests", type=int, default=25, help="requests per client")
    a = p.parse_args(argv)
    counts = [int(x) for x in a.clients.split(",") if x]
    if not counts or min(counts) < 1 or a.requests < 1:
        p.error("--clients needs positive counts and --requests >= 1")
    import torch

    torch.set_num_threads(1)
    from anchoralign.models.rollout import load_rollout_policy

    tmp = tempfile.TemporaryDirectory()
    export = Path(a.policy) if a.policy else default_export(Path(tmp.name) / "export")
    reference = load_rollout_policy(export)
    size = int(reference.image_size or 64)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_serve, args=(str(export), q), daemon=True)
    proc.start()
    rows = []
    try:
        url = q.get(timeout=300)
        run_row(url, 1, 2, size)  # warm-up: first-call allocations on the server
        for n in counts:
            r = run_row(url, n, a.requests, size)
            dropped, diff = 0, 0.0
            for c_obs, c_rep in zip(r.pop("obs"), r.pop("replies")):
                for o, rep in zip(c_obs, c_rep):
                    if rep is None or rep.shape != (reference.full_chunk_size, 7):
                        dropped += 1
                        continue
                    ob = type("Obs", (), {"images": {"front": o["observation/images/front"],
                                                     "wrist": o["observation/images/wrist"]},
                                          "proprio": o["observation/state"], "instruction": o["prompt"]})
                    diff = max(diff, float(np.abs(rep - reference.act_chunk(ob)).max()))
            rows.append({**r, "dropped": dropped, "max_abs_diff": diff})
    finally:
        q.put("stop")
        proc.join(30)
        if proc.is_alive():
            proc.terminate()
        tmp.cleanup()
    load = os.getloadavg()
    print(f"policy server on localhost: {export if a.policy else 'tiny default (shipped tiny VLM, LoRA r8, '}"
          f"{'' if a.policy else 'bridge_attention, untrained head)'}; one inference thread, torch 1 thread; "
          f"{os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"{'clients x requests':>18} {'req/s':>7} {'p50 ms':>8} {'p99 ms':>8} {'dropped':>8} {'max |served - in-process|':>26}")
    for r in rows:
        print(f"{str(r['clients']) + ' x ' + str(r['requests']):>18} {r['throughput']:>7.2f} {r['p50_ms']:>8.1f} "
              f"{r['p99_ms']:>8.1f} {r['dropped']:>8} {r['max_abs_diff']:>26.2e}")
    return rows


if __name__ == "__main__":
    main()
