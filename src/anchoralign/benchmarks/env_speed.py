"""Speed of the embedded tabletop world on this machine (prints a table).

    python -m anchoralign.benchmarks.env_speed [--steps 150] [--image-size 64] [--renders 100]

Rows: the light robot look (default; collision hulls, no floor reflection) and the full look
(robosuite's 180k-triangle Panda meshes). Columns: env steps/s with the scripted expert acting and
both cameras' frames read at every step (collection) and at every 4th (a rollout that replans every
4 steps: the frames in between are never rendered, sim/tabletop/env.LazyFrames), physics-only
ms/step, render ms/frame (one camera), reset ms. The two steps/s columns alternate in blocks of
episodes within one run, so load on the machine falls on both alike.
"""

from __future__ import annotations

import argparse
import os
import time


def measure(light: bool, steps: int, image_size: int, renders: int) -> dict:
    from anchoralign.sim.tabletop import ScriptedExpert, TabletopConfig, TabletopEnv

    t0 = time.perf_counter()
    env = TabletopEnv(TabletopConfig(image_size=image_size, light_robot=light))
    build = time.perf_counter() - t0
    try:
        ex = ScriptedExpert(env)
        # full env steps (physics + the frames read), expert acting, episodes back to back
        n = {1: 0, 4: 0}
        wall = {1: 0.0, 4: 0.0}
        seed, resets, t_reset = 0, 0, 0.0
        while min(n.values()) < steps:
            read_every = 1 if n[1] <= n[4] else 4
            t1 = time.perf_counter()
            obs = env.reset(seed)
            t_reset += time.perf_counter() - t1
            resets += 1
            ex.reset()
            done, k = False, 0
            t0 = time.perf_counter()
            while not done:
                if k % read_every == 0:
                    dict(obs.images)
                obs, _, done, _ = env.step(ex.act(obs))
                k += 1
            wall[read_every] += time.perf_counter() - t0
            n[read_every] += k
            seed += 1
        # renders alone
        env.render()
        t0 = time.perf_counter()
        for _ in range(renders):
            env.render()
        render_ms = (time.perf_counter() - t0) / (renders * len(env.camera_names)) * 1000
        # physics alone: robosuite step without our rendering
        env.reset(0)
        t0 = time.perf_counter()
        for _ in range(min(steps, 50)):
            env.task.step([0, 0, 0, 0, 0, 0, -1])
        phys_ms = (time.perf_counter() - t0) / min(steps, 50) * 1000
    finally:
        env.close()
    return {
        "look": "light" if light else "full",
        "steps_per_s": n[1] / wall[1],
        "steps_per_s_read4": n[4] / wall[4],
        "physics_ms": phys_ms,
        "render_ms": render_ms,
        "reset_ms": t_reset / resets * 1000,
        "build_s": build,
    }


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--renders", type=int, default=100)
    a = p.parse_args(argv)
    rows = [measure(light, a.steps, a.image_size, a.renders) for light in (True, False)]
    print(f"tabletop env, {a.image_size}x{a.image_size}, cameras front+wrist, {os.cpu_count()} CPUs")
    print(f"{'look':<6} {'steps/s':>8} {'steps/s, read every 4th':>24} {'physics ms/step':>16} {'render ms/frame':>16} "
          f"{'reset ms':>9} {'build s':>8}")
    for r in rows:
        print(
            f"{r['look']:<6} {r['steps_per_s']:>8.1f} {r['steps_per_s_read4']:>24.1f} {r['physics_ms']:>16.2f} "
            f"{r['render_ms']:>16.2f} "
            f"{r['reset_ms']:>9.1f} {r['build_s']:>8.2f}"
        )
    return rows


if __name__ == "__main__":
    main()
