"""How far can behaviour cloning get on the embedded demos when perception is solved? (prints a table)

    python -m experiments.privileged_bc [--demos 50,100,200] [--episodes 50] [--steps 4000]

An MLP reads the proprio plus the true target-object and plate positions (what the scripted expert
reads; no images) and predicts the K-action chunk with the Bridge Attention head's L1 loss. It is
scored on the standard `tabletop` suite through the evaluation runner, each chunk executed
open-loop as the VLA executes its chunks (`--replan-every k` replans every k steps instead). Its
success is the ceiling that the demos themselves (how many, K, open-loop chunks) put on any policy
trained on them: a VLA that must also *see* the target cannot do better.

Demos are the scripted expert's successful episodes with `collect_demos`' seeds
(`seed * 1_000_003 + attempt`), so the first N are the default dataset's first N episodes.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.data.collect import EPISODE_SEED_STRIDE
from anchoralign.data.grounding import scene_grounding
from anchoralign.models.grounding import GROUNDING_FEATURES

# the five numbers the scripted expert reads (data/grounding.py: the locator learns the same ones)
FEATURES = GROUNDING_FEATURES
scene_features = scene_grounding


@dataclass
class PrivilegedDemos:
    proprio: np.ndarray  # [N, 8]
    features: np.ndarray  # [N, len(FEATURES)]
    actions: np.ndarray  # [N, 7]
    episode: np.ndarray  # [N] episode index, frames in time order
    wall_s: float

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self.episode) else 0

    def first(self, n: int) -> "PrivilegedDemos":
        keep = self.episode < n
        return PrivilegedDemos(self.proprio[keep], self.features[keep], self.actions[keep], self.episode[keep], self.wall_s)

    def chunks(self, k: int) -> np.ndarray:
        """[N, k, 7] targets: actions t..t+k-1, the episode's last action repeated past its end."""
        out = np.empty((len(self.actions), k, 7), np.float32)
        for e in np.unique(self.episode):
            idx = np.flatnonzero(self.episode == e)
            for j, i in enumerate(idx):
                out[i] = self.actions[idx[np.minimum(np.arange(j, j + k), len(idx) - 1)]]
        return out


def collect_privileged(n_episodes: int, seed: int = 0, max_steps: int = 150, progress: bool = True,
                       dart_noise: float = 0.0) -> PrivilegedDemos:
    """The scripted expert's successful episodes, recorded with the privileged features (`dart_noise`:
    collect_demos' DART noise, m per step)."""
    from tqdm.auto import tqdm

    from anchoralign.data.collect import run_expert_episode
    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

    t0 = time.perf_counter()
    env = TabletopEnv(TabletopConfig(image_size=16, max_steps=max_steps, split="train"))  # images unused
    cols: dict[str, list] = {"proprio": [], "features": [], "actions": [], "episode": []}
    kept = tried = 0
    try:
        with tqdm(total=n_episodes, desc="privileged demos", unit="ep", disable=not progress) as bar:
            while kept < n_episodes:
                if tried >= 2 * n_episodes + 10:
                    raise RuntimeError(f"the expert kept only {kept} of {tried} episodes")
                ep = run_expert_episode(env, seed * EPISODE_SEED_STRIDE + tried, keep_images=False,
                                        dart_noise=dart_noise)
                tried += 1
                if ep.success:
                    n = len(ep.actions)
                    cols["proprio"].append(ep.states)
                    cols["actions"].append(ep.actions)
                    cols["features"].append(np.repeat(scene_features(env.scene)[None], n, 0))
                    cols["episode"].append(np.full(n, kept))
                    kept += 1
                    bar.update(1)
    finally:
        env.close()
    return PrivilegedDemos(*(np.concatenate(cols[k]) for k in ("proprio", "features", "actions", "episode")),
                           time.perf_counter() - t0)


def mlp_inputs(proprio: np.ndarray, features: np.ndarray, relative: bool = False) -> np.ndarray:
    """[N, D] the MLP's input: proprio + features, and with `relative` also the target's and the plate's
    x/y minus the gripper's (what the controller must close; an MLP on absolute positions learns the
    subtraction from the demos)."""
    parts = [proprio, features]
    if relative:
        eef = proprio[..., :2]
        parts += [features[..., 0:2] - eef, features[..., 3:5] - eef]
    return np.concatenate(parts, -1).astype(np.float32)


class PrivilegedMLP(nn.Module):
    """(proprio, privileged features) -> [K, 7] action chunk; inputs z-scored with the demos' stats."""

    def __init__(self, in_dim: int, chunk_size: int, width: int = 256):
        super().__init__()
        self.chunk_size = chunk_size
        self.relative = False  # mlp_inputs(..., relative): set by fit
        self.register_buffer("mean", torch.zeros(in_dim))
        self.register_buffer("std", torch.ones(in_dim))
        self.net = nn.Sequential(nn.Linear(in_dim, width), nn.GELU(), nn.Linear(width, width), nn.GELU(),
                                 nn.Linear(width, chunk_size * 7))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std).view(-1, self.chunk_size, 7)


def fit(demos: PrivilegedDemos, chunk_size: int = 8, steps: int = 4000, batch_size: int = 256, lr: float = 1e-3,
        seed: int = 0, relative: bool = False) -> tuple[PrivilegedMLP, float]:
    """Train the MLP with L1 on the chunks; returns (model, final training L1 over all frames)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    x = torch.from_numpy(mlp_inputs(demos.proprio, demos.features, relative))
    y = torch.from_numpy(demos.chunks(chunk_size))
    model = PrivilegedMLP(x.shape[1], chunk_size)
    model.relative = relative
    model.mean.copy_(x.mean(0))
    model.std.copy_(x.std(0) + 1e-6)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        b = torch.randint(0, len(x), (batch_size,), generator=g)
        loss = F.l1_loss(model(x[b]), y[b])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = float(F.l1_loss(model(x), y))
    return model.eval(), final


class PrivilegedBCPolicy:
    """A RolloutPolicy that reads the privileged features from its env's current scene."""

    def __init__(self, model: PrivilegedMLP, env, noise_cm: float = 0.0, seed: int = 0):
        self.model, self.env = model, env
        self.chunk_size = model.chunk_size
        self.noise_cm, self.rng = float(noise_cm), np.random.default_rng(seed)
        self.offset = np.zeros(len(FEATURES), np.float32)

    def reset(self) -> None:
        # a perception module's error: one fixed offset of the target's and the plate's x/y per episode
        self.offset = np.zeros(len(FEATURES), np.float32)
        if self.noise_cm:
            self.offset[[0, 1, 3, 4]] = self.rng.normal(0.0, self.noise_cm / 100 / np.sqrt(2), 4)

    @torch.no_grad()
    def act_chunk(self, obs) -> np.ndarray:
        x = mlp_inputs(np.asarray(obs.proprio, np.float32), scene_features(self.env.scene) + self.offset,
                       self.model.relative)
        return self.model(torch.from_numpy(x)[None])[0].numpy()


@dataclass
class PrivilegedBCFactory:
    """Picklable for the runner's worker processes: carries the weights, builds a policy per env."""

    state: dict
    in_dim: int
    chunk_size: int
    name: str = "privileged_bc"
    noise_cm: float = 0.0
    relative: bool = False

    def __call__(self, env) -> PrivilegedBCPolicy:
        model = PrivilegedMLP(self.in_dim, self.chunk_size)
        model.load_state_dict(self.state)
        model.relative = self.relative
        return PrivilegedBCPolicy(model.eval(), env, self.noise_cm, seed=0)


def factory_for(model: PrivilegedMLP, noise_cm: float = 0.0) -> PrivilegedBCFactory:
    return PrivilegedBCFactory({k: v.clone() for k, v in model.state_dict().items()}, int(model.mean.numel()),
                               model.chunk_size, noise_cm=noise_cm, relative=getattr(model, "relative", False))


def main(argv: list[str] | None = None) -> list[dict]:
    from anchoralign.evaluation.runner import evaluate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default="50,100,200", help="comma-separated demo counts (each trains its own MLP)")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes on the tabletop suite")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--chunk-size", type=int, default=8)
    ap.add_argument("--replan-every", type=int, default=None, help="default: execute each chunk open-loop")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="the demos' and the fit's seed")
    ap.add_argument("--eval-seed", type=int, default=None, help="the benchmark's scene seed (default: its own, 0)")
    ap.add_argument("--noise-cm", default="0",
                    help="comma-separated perception errors to test: a fixed per-episode offset of the target's and "
                         "the plate's x/y with this RMS length (cm); each is rolled out with the largest demo count's MLP")
    ap.add_argument("--relative", action="store_true",
                    help="also hand the MLP the target's and the plate's x/y minus the gripper's")
    ap.add_argument("--dart-noise", type=float, default=0.0,
                    help="collect the demos with DART's executed noise of this std (m per step; data/collect.py)")
    args = ap.parse_args(argv)
    counts = sorted({int(c) for c in args.demos.split(",")})
    if counts[0] < 1:
        raise SystemExit("--demos: counts must be >= 1")
    torch.set_num_threads(1)
    demos = collect_privileged(counts[-1], seed=args.seed, dart_noise=args.dart_noise)
    print(f"collected {demos.n_episodes} privileged demos ({len(demos.actions)} frames) in {demos.wall_s:.0f} s")
    rows = []
    for n in counts:
        t0 = time.perf_counter()
        model, l1 = fit(demos.first(n), chunk_size=args.chunk_size, steps=args.steps, seed=args.seed,
                        relative=args.relative)
        res = evaluate(factory_for(model), "tabletop", episodes=args.episodes, workers=args.workers,
                       replan_every=args.replan_every, progress=True, checkpoint_name=f"privileged_bc_{n}",
                       measure_alignment=False, seed=args.eval_seed)
        rows.append({"demos": n, "frames": int((demos.episode < n).sum()), "train_l1": l1,
                     "success": float(res.summary["pooled"]), "episodes": args.episodes,
                     "wall_s": time.perf_counter() - t0})
    noises = sorted({float(x) for x in args.noise_cm.split(",")} - {0.0})
    for cm in noises:
        res = evaluate(factory_for(model, cm), "tabletop", episodes=args.episodes, workers=args.workers,
                       replan_every=args.replan_every, progress=True, checkpoint_name=f"privileged_bc_{n}_noise{cm:g}",
                       measure_alignment=False, seed=args.eval_seed)
        rows.append({"demos": n, "noise_cm": cm, "frames": rows[-1]["frames"], "train_l1": l1,
                     "success": float(res.summary["pooled"]), "episodes": args.episodes})
    replan = f"replan every {args.replan_every}" if args.replan_every else f"open-loop chunks of {args.chunk_size}"
    inputs = "absolute + relative positions" if args.relative else "absolute positions"
    dart = f", DART demos ({args.dart_noise:g} m per step)" if args.dart_noise else ""
    print(f"\nprivileged BC on tabletop ({args.episodes} episodes, {replan}, {args.steps} steps, {inputs}{dart})")
    print("| demos | perception error (cm) | frames | train L1 | success |\n|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['demos']} | {r.get('noise_cm', 0):g} | {r['frames']} | {r['train_l1']:.4f} | {r['success']:.0%} |")
    return rows


if __name__ == "__main__":
    main()
