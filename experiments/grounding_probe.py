"""Can the frozen VLM's states say where the instructed object is? (prints a table)

    python -m experiments.grounding_probe [--fit-on demos,demos+free,free] [--readout slot|attention]
        [--layer 0] [--cond queries-flat|queries-mean|oracle] [--cond-layer 0] [--cache PATH] [overrides ...]

The scripted expert reads five numbers (the target's x, y and height, the plate's x and y), and BC
handed them succeeds 80 % from the 100 demos (`experiments.privileged_bc`). This probe asks how well
a small readout of the frozen shipped VLM's states can tell them, trained on

- `demos`: the train episodes' frames (the head warm-up's cache, as the rollout sees them), each
  labelled with its episode's initial positions;
- `free`: `--free-scenes` rendered scenes (a reset of the tabletop world, no expert), less a
  held-out fifth (at most 500);
- `demos+free`: both.

It is scored on the held-out rendered scenes (layouts no arm fitted) and on the validation
episodes' frames: all of them, and their first fifth (before the target is picked up, so that the
initial position is still where the object is).

Readouts: `attention` (a query made from the condition attends twice over the vision tokens, then
an MLP regresses the five numbers) and `slot` (each token scores its match with the condition and
predicts its own position; the answer is the score-weighted mean: the product's TargetLocator,
models/grounding.py). The condition is the action queries' states at `--cond-layer` (all of them,
or their mean) or, as a control, the true target colour and shape as one-hot codes (`oracle`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.data.grounding import scene_grounding as scene_features
from anchoralign.models.grounding import GROUNDING_FEATURES as FEATURES
from anchoralign.training.head_warmup import HeadWarmupConfig, cache_contexts, cache_datamodule


def demo_features(n_episodes: int, lengths: list[int], seed: int = 0) -> list[np.ndarray]:
    """Per-episode [5] features of the default dataset's episodes (collect_demos' seeds, replayed without images)."""
    from anchoralign.data.collect import EPISODE_SEED_STRIDE, run_expert_episode
    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

    env = TabletopEnv(TabletopConfig(image_size=16, max_steps=150, split="train"))
    out, tried = [], 0
    try:
        while len(out) < n_episodes:
            ep = run_expert_episode(env, seed * EPISODE_SEED_STRIDE + tried, keep_images=False)
            tried += 1
            if ep.success:
                if len(ep.actions) != lengths[len(out)]:
                    raise RuntimeError(f"replayed episode {len(out)} has {len(ep.actions)} steps, the dataset "
                                       f"{lengths[len(out)]}: not the dataset's seeds")
                out.append(scene_features(env.scene))
    finally:
        env.close()
    return out


class Readout(nn.Module):
    """query (from the action-query states, or an oracle code) -> 2 rounds of attention over vision tokens -> 5."""

    def __init__(self, d: int, cond_dim: int | None = None, width: int = 128, heads: int = 4):
        super().__init__()
        self.cond = nn.Linear(cond_dim or d, width)
        self.kv = nn.Linear(d, width)
        self.kv_norm = nn.LayerNorm(d)
        self.attn = nn.ModuleList(nn.MultiheadAttention(width, heads, batch_first=True) for _ in range(2))
        self.ff = nn.ModuleList(nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.GELU()) for _ in range(2))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.GELU(), nn.Linear(width, len(FEATURES)))

    def forward(self, cond, tokens):
        q = self.cond(cond).unsqueeze(1)
        kv = self.kv(self.kv_norm(tokens))
        for a, f in zip(self.attn, self.ff):
            q = q + a(q, kv, kv, need_weights=False)[0]
            q = q + f(q)
        return self.out(q[:, 0])


class SlotReadout(nn.Module):
    """Where-is-X as pointing: each vision token scores how much it looks like the instruction's object
    (a bilinear match of the token with a code made from the condition) and predicts its own world
    position; the answer is the score-weighted mean of those positions. Nothing in it can name a scene,
    so what it learns must hold for any layout (translation-equivariant over tokens)."""

    def __init__(self, d: int, cond_dim: int, width: int = 64):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.key = nn.Linear(d, width)
        self.code = nn.Sequential(nn.Linear(cond_dim, width), nn.GELU(), nn.Linear(width, width))
        self.plate = nn.Linear(d, 1)
        self.pos = nn.Sequential(nn.Linear(d, width), nn.GELU(), nn.Linear(width, 3))
        self.height = nn.Sequential(nn.Linear(cond_dim, width), nn.GELU(), nn.Linear(width, 1))

    def forward(self, cond, tokens):
        v = self.norm(tokens)
        s = torch.einsum("bnw,bw->bn", self.key(v), self.code(cond)) / self.key.out_features ** 0.5
        pos = self.pos(v)  # [B, N, 3]: x, y of the token's object (normalised units), unused third
        t = torch.einsum("bn,bnk->bk", s.softmax(-1), pos[..., :2])
        p = torch.einsum("bn,bnk->bk", self.plate(v)[..., 0].softmax(-1), pos[..., :2])
        return torch.cat([t, self.height(cond), p], dim=1)


def fit_readout(cond, tokens, y, steps, batch, seed, lr=1e-3, kind="attention"):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    m = (Readout if kind == "attention" else SlotReadout)(tokens.shape[-1], cond.shape[-1])
    opt = torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        b = torch.randint(0, len(y), (batch,), generator=g)
        loss = F.smooth_l1_loss(m(cond[b].float(), tokens[b].float()), y[b], beta=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return m.eval()


@torch.no_grad()
def errors_cm(m, cond, tokens, y, mu, sd) -> np.ndarray:
    pred = torch.cat([m(cond[s:s + 256].float(), tokens[s:s + 256].float()) for s in range(0, len(y), 256)])
    pred, y = pred * sd + mu, y * sd + mu
    e = (pred - y).numpy() * 100
    return np.array([np.hypot(e[:, 0], e[:, 1]).mean(), np.abs(e[:, 2]).mean(), np.hypot(e[:, 3], e[:, 4]).mean()])


def frozen_run(overrides, num_workers: int = 1):
    """(config, set-up DataModule, eval-mode policy) of `+experiment=frozen_backbone` with `overrides`:
    the frozen shipped VLM on the default data, as train.py would build them."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from hydra.utils import instantiate

    from anchoralign.models.policy import build_policy
    from anchoralign.paths import conf_dir

    with initialize_config_dir(str(conf_dir()), version_base=None):
        cfg = compose("train", return_hydra_config=True,
                      overrides=["+experiment=frozen_backbone", f"data.num_workers={num_workers}", *overrides])
    HydraConfig.instance().set_config(cfg)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("fit")
    policy = build_policy(cfg).eval()
    policy.set_proprio_bounds(dm.norm_stats.proprio_q01, dm.norm_stats.proprio_q99)  # policy.locator.relative
    return cfg, dm, policy


def encode_all(args) -> dict:
    """Encode the demo frames and the free scenes through the frozen VLM, with their labels."""
    from anchoralign.data.transforms import center_crop_resize, to_float_chw
    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv
    from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES

    cfg, dm, policy = frozen_run(args.overrides)
    crop = float(cfg.data.augment.crop_area) if cfg.data.get("augment") else 1.0
    t0 = time.perf_counter()
    train, val = cache_datamodule(policy, dm, HeadWarmupConfig(steps=1))
    print(f"cache demos: {time.perf_counter() - t0:.0f} s ({len(train)} + {len(val)} frames)")

    src = dm.source
    n_ep = src.num_episodes
    lengths = [src.episode_length(e) for e in range(n_ep)]
    t0 = time.perf_counter()
    feats = demo_features(n_ep, lengths)
    print(f"replay labels: {time.perf_counter() - t0:.0f} s")
    y_tr = torch.from_numpy(np.concatenate([np.repeat(feats[e][None], lengths[e], 0) for e in dm.train_episodes]))
    y_va = torch.from_numpy(np.concatenate([np.repeat(feats[e][None], lengths[e], 0) for e in dm.val_episodes]))
    instr = {e: src.instruction(e) for e in range(n_ep)}

    def oracle(texts):
        v = torch.zeros(len(texts), len(COLOURS) + len(SHAPES))
        for i, t in enumerate(texts):
            w = t.split()
            c, s = w[w.index("the") + 1], w[w.index("the") + 2]
            v[i, COLOURS.index(c)] = 1
            v[i, len(COLOURS) + SHAPES.index(s)] = 1
        return v
    o_tr = oracle([instr[e] for e in dm.train_episodes for _ in range(lengths[e])])
    o_va = oracle([instr[e] for e in dm.val_episodes for _ in range(lengths[e])])

    # free scenes: a reset of the world (the expert's seeds are seed * STRIDE + attempt; these start far above)
    t0 = time.perf_counter()
    env = TabletopEnv(TabletopConfig(image_size=int(src.image_size) if hasattr(src, "image_size") else 128, split="train"))
    cams = tuple(cfg.data.source.cameras.keys())
    samples, fy, ftexts = [], [], []
    for i in range(args.free_scenes):
        obs = env.reset(seed=10_000_000 + i)
        img = to_float_chw(obs.images, cams, None)
        samples.append((img, obs.instruction, obs.proprio))
        fy.append(scene_features(env.scene))
        ftexts.append(obs.instruction)
    env.close()
    t_render = time.perf_counter() - t0

    class Loader:
        def __iter__(self):
            ns = dm.norm_stats
            for s in range(0, len(samples), 32):
                part = samples[s:s + 32]
                images = torch.stack([p[0] for p in part])
                if crop < 1:
                    images = center_crop_resize(images, crop)

                class B:
                    pass
                b = B()
                b.images, b.instructions = images, [p[1] for p in part]
                b.proprio = torch.as_tensor(np.stack([ns.normalize_proprio(np.asarray(p[2], np.float32)) for p in part]))
                b.actions = torch.zeros(len(part), policy.chunk_size, 7)
                b.action_is_pad = torch.ones(len(part), policy.chunk_size, dtype=torch.bool)
                yield b

        def __len__(self):
            return (len(samples) + 31) // 32
    t0 = time.perf_counter()
    free = cache_contexts(policy, Loader(), "cache free scenes") if samples else None
    print(f"free scenes: render {t_render:.0f} s, cache {time.perf_counter() - t0:.0f} s ({len(samples)})")
    fy = torch.from_numpy(np.stack(fy)) if samples else torch.zeros(0, 5)
    o_f = oracle(ftexts) if samples else torch.zeros(0, o_tr.shape[1])
    empty = torch.zeros(0, *train.raw.shape[1:], dtype=train.raw.dtype)
    val_phase = torch.from_numpy(np.concatenate([np.arange(lengths[e]) / lengths[e] for e in dm.val_episodes]))
    return {"train_q": train.queries, "train_r": train.raw, "val_q": val.queries, "val_r": val.raw, "val_phase": val_phase,
            "free_q": free.queries if free is not None else empty[:, :, :train.queries.shape[2]],
            "free_r": free.raw if free is not None else empty,
            "y_tr": y_tr, "y_va": y_va, "fy": fy, "o_tr": o_tr, "o_va": o_va, "o_f": o_f}



def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--free-scenes", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--layer", type=int, default=0, help="the decoder layer whose vision states the readout reads")
    ap.add_argument("--cond-layer", type=int, default=0, help="the decoder layer whose action-query states condition it")
    ap.add_argument("--cond", choices=("queries-flat", "queries-mean", "oracle"), default="queries-flat",
                    help="what tells the readout which object: the action queries' states (all of them, or their "
                         "mean), or the true colour and shape as one-hot codes")
    ap.add_argument("--readout", choices=("attention", "slot"), default="slot")
    ap.add_argument("--fit-on", default="demos,demos+free,free", help="comma-separated: demos | free | demos+free")
    ap.add_argument("--cache", default=None, help="a .pt file: load the encoded frames and labels from it when it "
                    "exists, else save them there (the encoding is most of the probe's time)")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from pathlib import Path

    if args.cache and Path(args.cache).is_file():
        d = torch.load(args.cache, weights_only=True)  # plain tensors only: nothing in it runs
    else:
        d = encode_all(args)
        if args.cache:
            torch.save(d, args.cache)
    train_q, train_r, val_q, val_r = d["train_q"], d["train_r"], d["val_q"], d["val_r"]
    y_tr, y_va, fy, o_tr, o_va, o_f = d["y_tr"], d["y_va"], d["fy"], d["o_tr"], d["o_va"], d["o_f"]
    mu, sd = y_tr.mean(0), y_tr.std(0) + 1e-6
    n_free = len(fy)
    n_fit_free = n_free - min(500, n_free // 5)  # the rest: rendered layouts no arm fits
    phase = d["val_phase"]

    def cond(split: str, mode: str) -> torch.Tensor:
        if mode == "oracle":
            return {"train": o_tr, "val": o_va, "free": o_f}[split]
        q = {"train": train_q, "val": val_q, "free": d["free_q"]}[split][:, args.cond_layer].float()
        return q.mean(1) if mode == "queries-mean" else q.flatten(1)

    tok = {"train": train_r[:, args.layer], "val": val_r[:, args.layer], "free": d["free_r"][:, args.layer]}
    print(f"\nreadout {args.readout}, vision states of layer {args.layer}, condition {args.cond} "
          f"(layer {args.cond_layer}), {args.steps} steps x {args.batch}")
    print("| fitted on | fitted frames: target xy cm | held-out scenes: target xy cm | plate xy cm | "
          "val episodes, first 20 %: target xy cm | val episodes, all: target xy cm | height cm | plate xy cm | s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for arm in args.fit_on.split(","):
        parts = {"demos": [("train", slice(None))], "free": [("free", slice(0, n_fit_free))],
                 "demos+free": [("train", slice(None)), ("free", slice(0, n_fit_free))]}[arm]
        ys = {"train": y_tr, "free": fy}
        c = torch.cat([cond(sp, args.cond)[sl] for sp, sl in parts])
        r = torch.cat([tok[sp][sl] for sp, sl in parts])
        y = torch.cat([ys[sp][sl] for sp, sl in parts])
        t0 = time.perf_counter()
        m = fit_readout(c, r, (y - mu) / sd, args.steps, args.batch, args.seed, kind=args.readout)
        fit = errors_cm(m, c, r, (y - mu) / sd, mu, sd)
        held = torch.arange(n_fit_free, n_free)
        hf = errors_cm(m, cond("free", args.cond)[held], tok["free"][held], (fy[held] - mu) / sd, mu, sd) if len(held) else [np.nan] * 3
        early = phase < 0.2
        ve = errors_cm(m, cond("val", args.cond)[early], tok["val"][early], (y_va[early] - mu) / sd, mu, sd)
        va = errors_cm(m, cond("val", args.cond), tok["val"], (y_va - mu) / sd, mu, sd)
        print(f"| {arm} | {fit[0]:.2f} | {hf[0]:.2f} | {hf[2]:.2f} | {ve[0]:.2f} | {va[0]:.2f} | {va[1]:.2f} | {va[2]:.2f} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
    base = (y_va - y_tr.mean(0)).numpy() * 100
    print(f"| (guess the train mean) | | | | | {np.hypot(base[:, 0], base[:, 1]).mean():.2f} | {np.abs(base[:, 2]).mean():.2f} | "
          f"{np.hypot(base[:, 3], base[:, 4]).mean():.2f} | |")


if __name__ == "__main__":
    main()
