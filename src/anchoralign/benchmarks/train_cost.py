"""Training cost of anchoring and alignment against standard BC (paper appendix "Training Cost Comparison").

    python -m anchoralign.benchmarks.train_cost backbone=tiny_vlm steps=20 out=cost_tiny.json
    python -m anchoralign.benchmarks.train_cost backbone=qwen25_0_5b_shape steps=10 out=cost_05b.json
    # more keys: warmup=2 batch_size=N threads=2 device=cpu|cuda seed=0 mem_steps=1 vqa_batch=N, and any
    # Hydra override of conf/train.yaml with a dot in it (policy.num_action_queries=64, backbone.image_size=112)

One policy is built from `conf/train.yaml` with `backbone=NAME`; each arm composes its experiment
(`bc_baseline`, `anchor_only`, `align_only`, `anchor_align`, `cotrain`, `cotrain_ki`) and gets its own
`AnchorAlignModule` over that same policy, so the arms share the weights (timing does not depend on
their values) and the optimizer built by `configure_optimizers`. An arm whose experiment changes the
`policy` node (`cotrain_ki`: the stop-gradient and the FAST rows) gets its own policy, built the same
way with the same seed, and its own optimizer.

The co-training arms (paper: "a full VQA forward and backward pass (with batch size 16) at every
training step" beside a robot batch of 32) draw their VQA batch, `vqa_batch` items (default: half the
robot batch, the paper's 16:32), from a synthetic LLaVA-style corpus through the real co-training
source; `cotrain_ki` fits its FAST tokenizer on smooth synthetic chunks, the batch's kind (random-walk
translations and rotations, a gripper held per chunk), so the FAST sequence has a realistic length
(reported as `fast_tokens_per_chunk`; the embedded demos give ~15 at vocab 256). A training step is what Lightning's automatic
optimisation does: zero_grad, `compute_losses(batch)["loss"]`, backward, gradient clipping
(`trainer.gradient_clip_val`), optimizer step. On CUDA it runs under bf16 autocast (the
`trainer=gpu` precision), so the teacher runs in bf16 too.

Timing: warm-up rounds are excluded, then `steps` rounds, each one step of every arm in a
rotating order (round-robin; no arm always follows the same one). Reported: the median s/step
per arm and its ratio to BC's median (`ratio_vs_bc`), plus two checks for a shared machine: the
median of the per-round ratios (`ratio_vs_bc_paired`) and the ratio of process CPU seconds.
Presets (PRESETS) pick a CPU-sized batch per backbone; every key can be overridden.

Memory: after timing, `mem_steps` more steps per arm with the allocator trimmed before each
one (glibc `malloc_trim`, mmap threshold 64 KiB so freed tensors leave the process), the peak
RSS during the step (VmHWM, reset through /proc/self/clear_refs; a 1 ms sampler of
/proc/self/statm where that reset is refused) minus the RSS just before it. On CUDA, max
allocated minus allocated before, the peak reset before each step.

Parameters: trainable / frozen over the policy (shared by all arms; W_proj trains in every arm
but only receives a gradient where L_align trains) and the anchor's own weights
(`AnchorTeacher.parameters()`: 0 under LoRA, where the teacher is the same weights with the
adapters disabled; a full frozen copy under full finetuning).

The floor (`floor_ratio`, benchmarks/flops.py): 1 + FLOPs of one decoder forward over the vision
and text positions / FLOPs of a BC training step, from the model's configs.
"""

from __future__ import annotations

import ctypes
import json
import os
import statistics
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from anchoralign.paths import conf_dir

ARMS = ("bc", "anchor_only", "align_only", "full", "cotrain", "cotrain_ki")
EXPERIMENTS = {"bc": "bc_baseline", "anchor_only": "anchor_only", "align_only": "align_only", "full": "anchor_align",
               "cotrain": "cotrain", "cotrain_ki": "cotrain_ki"}
CONF_DIR = conf_dir()
INSTRUCTION = "put the red mug on the green plate"
PAPER_RATIO = 1.28
PAPER_RATIO_KI = 1.95  # Co-training + KI: 2.50 vs 1.28 s/it ("+95%", appendix table "Training cost")
VQA_QUESTION, VQA_ANSWER = "what colour is the mug on the left of the plate ?", "red"


@dataclass(frozen=True)
class Preset:
    batch_size: int | None  # None: the data config's batch size
    overrides: tuple[str, ...] = ()


# Per-backbone defaults; every one can be overridden on the command line.
PRESETS = {
    # timing does not depend on the weights: random init, so no pretrained asset is needed; batch 8
    # (training uses 32) keeps 4 arms x 12 rounds within a few minutes on a shared 2-core CPU
    "tiny_vlm": Preset(batch_size=8, overrides=("backbone.pretrained=false",)),
    # VLA-Adapter: 64 action queries. To fit a 2-core CPU: batch 1, a 112-px grid (64 patches per
    # camera instead of 256) and 4 of the 24 decoder layers (the floor at 24 layers is printed too)
    "qwen25_0_5b_shape": Preset(batch_size=1, overrides=("policy.num_action_queries=64", "backbone.image_size=112",
                                                         "backbone.num_layers=4")),
}

KNOWN = {"backbone": "tiny_vlm", "steps": "10", "warmup": "2", "out": None, "batch_size": None, "threads": "2",
         "device": "cpu", "seed": "0", "mem_steps": "1", "vqa_batch": None}


# --- arguments -------------------------------------------------------------------------------------

def parse_args(argv: list[str]) -> tuple[dict[str, Any], list[str]]:
    opts = dict(KNOWN)
    hydra_overrides = []
    for a in argv:
        if "=" not in a:
            raise SystemExit(f"arguments are key=value (known keys: {', '.join(KNOWN)}; Hydra overrides contain a dot); got {a!r}")
        k, v = a.split("=", 1)
        if k in KNOWN:
            opts[k] = v
        elif "." in k.lstrip("+~"):
            hydra_overrides.append(a)
        else:
            raise SystemExit(f"unknown key {k!r}; known: {', '.join(KNOWN)} (or a Hydra override such as policy.num_action_queries=64)")
    for k in ("steps", "warmup", "threads", "seed", "mem_steps"):
        try:
            opts[k] = int(opts[k])
        except ValueError:
            raise SystemExit(f"{k} must be an integer, got {opts[k]!r}") from None
    if opts["steps"] < 1:
        raise SystemExit(f"steps must be >= 1, got {opts['steps']}")
    for k in ("batch_size", "vqa_batch"):
        if opts[k] is not None:
            opts[k] = int(opts[k])
    if opts["device"] not in ("cpu", "cuda"):
        raise SystemExit(f"device must be cpu or cuda, got {opts['device']!r}")
    if opts["device"] == "cuda" and not torch.cuda.is_available():
        raise SystemExit("device=cuda but no CUDA device is visible; use device=cpu")
    return opts, hydra_overrides


# --- memory ----------------------------------------------------------------------------------------

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _libc():
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:
        return None


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def _hwm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class PeakMemory:
    """Peak memory of one step above the level just before it (MB)."""

    def __init__(self, device: str):
        self.device = device
        self.libc = _libc() if device == "cpu" else None
        self.method = "cuda_max_allocated" if device == "cuda" else ("vmhwm" if _reset_hwm() else "statm_sampler")
        self._stop = threading.Event()
        self._peak = 0
        self._thread = None

    def tighten_allocator(self) -> None:
        if self.libc is not None:
            M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
            self.libc.mallopt(M_MMAP_THRESHOLD, 64 * 1024)
            self.libc.mallopt(M_TRIM_THRESHOLD, 128 * 1024)

    def start(self) -> None:
        if self.device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated()
            return
        if self.libc is not None:
            self.libc.malloc_trim(0)
        self.base = _rss_bytes()
        if self.method == "vmhwm":
            _reset_hwm()
            return
        self._peak = self.base
        self._stop.clear()

        def sample():
            while not self._stop.is_set():
                self._peak = max(self._peak, _rss_bytes())
                time.sleep(0.001)

        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()

    def stop(self) -> float:
        if self.device == "cuda":
            torch.cuda.synchronize()
            peak = torch.cuda.max_memory_allocated()
        elif self.method == "vmhwm":
            peak = _hwm_bytes()
        else:
            self._stop.set()
            self._thread.join()
            peak = max(self._peak, _rss_bytes())
        return max(0, peak - self.base) / 2**20


# --- building --------------------------------------------------------------------------------------

def compose_arm(backbone: str, arm: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=[f"backbone={backbone}", f"+experiment={EXPERIMENTS[arm]}", *overrides])


def smooth_chunks(n: int, K: int, seed: int = 0):
    """[n, K, 7] normalised chunks shaped like demos: random-walk arm deltas, a gripper held per chunk."""
    import numpy as np

    from anchoralign.data.schema import ACTION_DIM

    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.6, 0.6, (n, 1, ACTION_DIM - 1)) + rng.normal(0, 0.05, (n, K, ACTION_DIM - 1)).cumsum(1)
    grip = np.repeat((rng.random((n, 1, 1)) > 0.5).astype(float), K, axis=1)
    return np.concatenate([np.clip(x, -1, 1), grip], axis=2)


def synthetic_vqa(folder: Path, num_cameras: int, image_size: int):
    """A 16-item LLaVA-style corpus of random images through the real co-training source."""
    import numpy as np
    from PIL import Image

    from anchoralign.data.vqa_cotrain import CotrainVQASource

    rng = np.random.default_rng(0)
    recs = []
    for i in range(16):
        Image.fromarray(rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8)).save(folder / f"{i}.png")
        recs.append({"image": f"{i}.png", "conversations": [{"from": "human", "value": f"<image>\n{VQA_QUESTION}"},
                                                             {"from": "gpt", "value": VQA_ANSWER}]})
    (folder / "vqa.json").write_text(json.dumps(recs))
    return CotrainVQASource(folder / "vqa.json", num_cameras=num_cameras, image_size=image_size)


def build_arms(backbone: str, overrides: list[str], vqa_batch: int = 4, seed: int = 0):
    """(BC's policy, {arm: AnchorAlignModule}, BC's optimizer, composed configs); arms share BC's policy
    unless their experiment changes the `policy` node (module.policy is then their own)."""
    import tempfile

    from omegaconf import OmegaConf

    from anchoralign.data.fast_tokenizer import FastTokenizer
    from anchoralign.models.policy import build_policy
    from anchoralign.training.module import AnchorAlignModule, CotrainVQA, ObjectiveConfig, OptimConfig

    if not (CONF_DIR / "backbone" / f"{backbone}.yaml").exists():
        names = sorted(p.stem for p in (CONF_DIR / "backbone").glob("*.yaml"))
        raise SystemExit(f"no backbone config {backbone!r} in {CONF_DIR / 'backbone'}; choose one of {names}")
    cfgs = {arm: compose_arm(backbone, arm, overrides) for arm in ARMS}
    ref = cfgs["bc"]
    for arm, cfg in cfgs.items():  # the arms may differ in their objective (and, with their own policy, its node)
        for node in ("backbone", "action_head", "optim"):
            if OmegaConf.to_container(cfg[node], resolve=True) != OmegaConf.to_container(ref[node], resolve=True):
                raise ValueError(f"experiment {EXPERIMENTS[arm]} changes `{node}`; the arms must share the model")
    policies: dict[str, Any] = {}

    def policy_of(cfg):
        key = json.dumps(OmegaConf.to_container(cfg.policy, resolve=True), sort_keys=True)
        if key not in policies:
            torch.manual_seed(seed)
            policies[key] = build_policy(cfg)
        return policies[key]

    policy = policy_of(ref)
    stats = synthetic_norm_stats()
    modules = {}
    with tempfile.TemporaryDirectory() as tmp:
        for arm, cfg in cfgs.items():
            obj = ObjectiveConfig(**OmegaConf.to_container(cfg.objective, resolve=True), ablation=str(cfg.ablation.name))
            optim = OptimConfig(**OmegaConf.to_container(cfg.optim, resolve=True))
            pol = policy_of(cfg)
            cotrain = fast = None
            if obj.lambda_vqa > 0:
                size = int(getattr(getattr(pol.backbone, "config", None), "image_size", 64))
                cotrain = CotrainVQA(synthetic_vqa(Path(tmp), pol.backbone.num_cameras, size), batch_size=vqa_batch, seed=seed)
            if obj.lambda_fast > 0:
                fast = FastTokenizer.fit(smooth_chunks(2000, pol.chunk_size, seed), scale=float(cfg.fast.scale),
                                         vocab_size=int(cfg.fast.vocab_size))
            modules[arm] = AnchorAlignModule(pol, obj, optim, norm_stats=stats, cotrain=cotrain, fast_tokenizer=fast)
            if pol.reads_locator_once:  # a step reads its episode's answer from the table (the batch's episode 0)
                modules[arm].set_episode_grounding(torch.zeros(1, 5))
    opt = modules["bc"].configure_optimizers()["optimizer"]
    return policy, modules, opt, cfgs


def arm_optimizers(policy, modules, opt) -> dict[str, Any]:
    """BC's optimizer for the arms on BC's policy; one per other policy (built by that arm's module)."""
    own: dict[int, Any] = {id(policy): opt}
    for m in modules.values():
        if id(m.policy) not in own:
            own[id(m.policy)] = m.configure_optimizers()["optimizer"]
    return {arm: own[id(m.policy)] for arm, m in modules.items()}


def synthetic_norm_stats():
    """[-1, 1] bounds on every dimension: the raw label space then equals the normalised one."""
    import numpy as np

    from anchoralign.data.normalize import NormStats
    from anchoralign.data.schema import ACTION_DIM, PROPRIO_DIM

    return NormStats(action_q01=-np.ones(ACTION_DIM), action_q99=np.ones(ACTION_DIM), proprio_q01=-np.ones(PROPRIO_DIM),
                     proprio_q99=np.ones(PROPRIO_DIM), source="train_cost: synthetic [-1, 1] bounds")


def synthetic_batch(policy, batch_size: int, device: str, seed: int = 0):
    from anchoralign.data.schema import PROPRIO_DIM, Batch

    g = torch.Generator().manual_seed(seed)
    bb = policy.backbone
    size = int(getattr(getattr(bb, "config", None), "image_size", 64))
    K = policy.chunk_size
    # demo-like chunks (smooth_chunks): what FAST compresses as it would real ones; the other arms'
    # timing does not depend on the values
    actions = torch.as_tensor(smooth_chunks(batch_size, K, seed + 1), dtype=torch.float32)
    return Batch(
        images=torch.rand(batch_size, bb.num_cameras, 3, size, size, generator=g),
        instructions=[INSTRUCTION] * batch_size,  # one length: no padding
        proprio=torch.randn(batch_size, PROPRIO_DIM, generator=g),
        actions=actions,
        action_is_pad=torch.zeros(batch_size, K, dtype=torch.bool),
        episode_index=torch.zeros(batch_size, dtype=torch.long),
        frame_index=torch.zeros(batch_size, dtype=torch.long),
    ).to(device)


def param_counts(policy, module) -> dict[str, int]:
    policy = module.policy  # the arm's own (cotrain_ki: + the FAST rows)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    anchor = sum(p.numel() for p in module.anchor.parameters()) if module.anchor is not None else 0
    return {"params_trainable": trainable, "params_frozen": frozen, "params_anchor": anchor}


# --- the step --------------------------------------------------------------------------------------

def make_step(module, opt, batch, clip: float | None, device: str):
    params = [p for g in opt.param_groups for p in g["params"]]
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device == "cuda" else None

    def step() -> tuple[float, float]:
        """(wall s, process CPU s) of one training step."""
        if device == "cuda":
            torch.cuda.synchronize()
        c0, t0 = time.process_time(), time.perf_counter()
        opt.zero_grad(set_to_none=True)
        if amp is not None:
            with amp:
                loss = module.compute_losses(batch)["loss"]
        else:
            loss = module.compute_losses(batch)["loss"]
        loss.backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(params, clip)
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t0, time.process_time() - c0

    return step


def measure(opts: dict[str, Any], overrides: list[str], progress: bool = True) -> dict[str, Any]:
    from anchoralign.benchmarks import flops

    torch.set_num_threads(opts["threads"])
    torch.manual_seed(opts["seed"])
    backbone, device = opts["backbone"], opts["device"]
    preset = PRESETS.get(backbone, Preset(batch_size=None))
    keys = {o.split("=", 1)[0] for o in overrides}
    overrides = [o for o in preset.overrides if o.split("=", 1)[0] not in keys] + overrides
    load_before = os.getloadavg()
    B = opts["batch_size"] or preset.batch_size or int(compose_arm(backbone, "bc", overrides).data.batch_size)
    vqa_batch = opts.get("vqa_batch") or max(1, round(B * 16 / 32))  # the paper's VQA 16 : robot 32
    policy, modules, opt, cfgs = build_arms(backbone, overrides, vqa_batch=vqa_batch, seed=opts["seed"])
    for m in modules.values():
        m.policy.to(device).train()
    optimizers = arm_optimizers(policy, modules, opt)
    batch = synthetic_batch(policy, B, device, opts["seed"])
    clip = cfgs["bc"].trainer.get("gradient_clip_val")
    steps = {arm: make_step(modules[arm], optimizers[arm], batch, clip, device) for arm in ARMS}
    ki = modules["cotrain_ki"]
    fast_tokens = sum(map(len, ki.fast_tokenizer.encode_batch(batch.actions.cpu().numpy()))) / B

    # Sequence lengths of this batch (one sample, no appended positions: T = P).
    with torch.no_grad():
        prefix = int(policy.backbone(batch.images[:1], batch.instructions[:1]).inputs_embeds.shape[1])
    shape = flops.shape_of(policy, B, prefix - policy.backbone.num_vision_tokens)
    anchor_input = str(cfgs["full"].objective.anchor_input)
    towers = anchor_input == "teacher_towers"
    bc_f, anchor_f = flops.step_flops(shape), flops.anchor_flops(shape, towers)
    floor = flops.floor_ratio(shape, towers)
    # What the anchor must hold beyond BC at least: the teacher's per-layer outputs over the prefix.
    bb = policy.backbone
    width = next(bb.parameters()).element_size()  # the weights' dtype (fp32 on CPU)
    teacher_mb = int(bb.num_layers) * B * shape.prefix * int(bb.hidden_size) * width / 2**20

    times: dict[str, list[float]] = {a: [] for a in ARMS}
    cpu: dict[str, list[float]] = {a: [] for a in ARMS}
    rounds = opts["warmup"] + opts["steps"]
    it = range(rounds)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"train_cost {backbone} (B={B})", unit="round", file=sys.stderr)
    for r in it:
        order = ARMS[r % len(ARMS):] + ARMS[:r % len(ARMS)]
        for arm in order:
            dt, dc = steps[arm]()
            if r >= opts["warmup"]:
                times[arm].append(dt)
                cpu[arm].append(dc)

    mem = PeakMemory(device)
    mem.tighten_allocator()
    peaks = {a: 0.0 for a in ARMS}
    for _ in range(max(1, opts["mem_steps"])):
        for arm in ARMS:
            mem.start()
            steps[arm]()
            peaks[arm] = max(peaks[arm], mem.stop())

    med_bc = statistics.median(times["bc"])
    cpu_bc = statistics.median(cpu["bc"])
    arms = {}
    for arm in ARMS:
        t = sorted(times[arm])
        q = statistics.quantiles(t, n=4) if len(t) >= 2 else [t[0]] * 3
        arms[arm] = {
            "s_per_step_median": statistics.median(t),
            "ratio_vs_bc": statistics.median(t) / med_bc,
            "peak_mem_mb": peaks[arm],
            **param_counts(policy, modules[arm]),
            "s_per_step_p25": q[0],
            "s_per_step_p75": q[2],
            "extra_mem_vs_bc_mb": peaks[arm] - peaks["bc"],
            # process CPU time: less sensitive to other processes on a shared machine than wall-clock
            "cpu_s_per_step_median": statistics.median(cpu[arm]),
            "cpu_ratio_vs_bc": statistics.median(cpu[arm]) / cpu_bc,
            # median over rounds of this arm's step / BC's step in the same round (cancels slow load drift)
            "ratio_vs_bc_paired": statistics.median(a / b for a, b in zip(times[arm], times["bc"])),
        }
    result = {
        "backbone": backbone,
        "batch_size": B,
        "vqa_batch": vqa_batch,
        "fast_tokens_per_chunk": fast_tokens,
        "fast_vocab": ki.fast_tokenizer.vocab_size,
        "steps": opts["steps"],
        "floor_ratio": floor,
        "anchor_input": anchor_input,
        "arms": arms,
        "warmup": opts["warmup"],
        "device": device if device == "cpu" else torch.cuda.get_device_name(),
        "threads": opts["threads"],
        "overrides": overrides,
        "sequence": {"vision": shape.vision_tokens, "text": shape.text_tokens, "queries": shape.queries,
                     "prefix": shape.prefix, "total": shape.seq},
        "flops": {"bc_step": bc_f.total, "bc_fwd": bc_f.fwd, "bc_bwd": bc_f.bwd, "anchor": anchor_f.total,
                  "parts": {k: {"fwd": v[0], "bwd": v[1]} for k, v in bc_f.parts.items()}},
        "memory_method": mem.method,
        "teacher_outputs_mb": teacher_mb,
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
    }
    if backbone == "qwen25_0_5b_shape":
        result["floor_ratio_real_towers"] = real_tower_floor(shape, cfgs["bc"], towers=towers)
        result["floor_ratio_24_layers"] = full_depth_floor(shape, towers)
        # VLA-Adapter's own layout: 224 px (256 patches per camera), real towers, 24 layers
        result["floor_ratio_vla_adapter"] = real_tower_floor(shape, cfgs["bc"], image_size=224, towers=towers)
    return result


def full_depth(shape):
    """The shape at Qwen2.5-0.5B's 24 layers (one head block per layer) when the run cut the depth."""
    from dataclasses import replace

    from anchoralign.benchmarks.shapes import QWEN25_0_5B

    L = QWEN25_0_5B["num_hidden_layers"]
    return replace(shape, decoder=replace(shape.decoder, layers=L), head=replace(shape.head, blocks=L))


def full_depth_floor(shape, towers: bool = False) -> float:
    from anchoralign.benchmarks import flops

    return flops.floor_ratio(full_depth(shape), towers)


def real_tower_floor(shape, cfg, image_size: int | None = None, towers: bool = False) -> float:
    """The floor at 24 layers with VLA-Adapter's real DINOv2-L + SigLIP-SO400M towers (analytic only)."""
    from dataclasses import replace

    from anchoralign.benchmarks import flops
    from anchoralign.benchmarks.shapes import prismatic_config

    size = int(image_size or cfg.backbone.image_size)
    pc = prismatic_config(image_size=size, num_cameras=shape.cameras, real_towers=True)
    return flops.floor_ratio(replace(full_depth(shape), towers=flops.towers_of(pc), image_size=size), towers)


# --- report ----------------------------------------------------------------------------------------

def markdown(res: dict[str, Any]) -> str:
    seq = res["sequence"]
    lines = [
        f"### Training cost: `{res['backbone']}`, batch {res['batch_size']}, {res['steps']} steps per arm "
        f"(after {res['warmup']} warm-up rounds), {res['device']}, {res['threads']} threads",
        "",
        "| arm | s/step (median) | p25–p75 | ratio vs BC | paired ratio | CPU-s ratio | peak mem MB | extra vs BC MB | trainable | frozen | anchor params |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for arm, a in res["arms"].items():
        lines.append(
            f"| {arm} | {a['s_per_step_median']:.4f} | {a['s_per_step_p25']:.4f}–{a['s_per_step_p75']:.4f} | "
            f"{a['ratio_vs_bc']:.3f}× | {a['ratio_vs_bc_paired']:.3f}× | {a['cpu_ratio_vs_bc']:.3f}× | {a['peak_mem_mb']:.1f} | {a['extra_mem_vs_bc_mb']:+.1f} | "
            f"{a['params_trainable']:,} | {a['params_frozen']:,} | {a['params_anchor']:,} |")
    full = res["arms"]["full"]["ratio_vs_bc"]
    f = res["flops"]
    lines += [
        "",
        f"- co-training arms: a VQA batch of {res.get('vqa_batch')} beside the robot batch of {res['batch_size']}; "
        f"cotrain_ki adds {res.get('fast_tokens_per_chunk', 0):.1f} FAST tokens per chunk (vocabulary "
        f"{res.get('fast_vocab')}); cotrain_ki vs BC **{res['arms']['cotrain_ki']['ratio_vs_bc']:.3f}×** "
        f"(paired {res['arms']['cotrain_ki']['ratio_vs_bc_paired']:.3f}×) against the paper's {PAPER_RATIO_KI}× (+95 %); "
        f"cotrain {res['arms']['cotrain']['ratio_vs_bc']:.3f}×; full {full:.3f}×",
        f"- floor (analytic): **{res['floor_ratio']:.3f}×** = 1 + {f['anchor'] / 1e9:.2f} GFLOP (teacher "
        f"{'towers + projector + ' if res.get('anchor_input') == 'teacher_towers' else ''}decoder forward "
        f"over {seq['prefix']} vision+text positions) / {f['bc_step'] / 1e9:.2f} GFLOP (BC step: "
        f"{f['bc_fwd'] / 1e9:.2f} fwd + {f['bc_bwd'] / 1e9:.2f} bwd)",
        f"- full vs BC: **{full:.3f}×** (paired {res['arms']['full']['ratio_vs_bc_paired']:.3f}×); / floor = "
        f"{full / res['floor_ratio']:.3f} ({'within' if full <= 1.05 * res['floor_ratio'] else 'NOT within'} 5% above it); "
        f"{'below' if full < PAPER_RATIO else 'NOT below'} the paper's {PAPER_RATIO}×",
        f"- sequence: {seq['vision']} vision + {seq['text']} text + {seq['queries']} query positions = {seq['total']}",
        f"- memory: {res['memory_method']}; the teacher's layer outputs over the prefix take "
        f"{res['teacher_outputs_mb']:.1f} MB (activations; the anchor owns {res['arms']['full']['params_anchor']:,} weights); load average before {fmt_load(res['loadavg_before'])}, "
        f"after {fmt_load(res['loadavg_after'])} on {res['cpu_count']} CPUs",
    ]
    if "floor_ratio_real_towers" in res:
        lines.append(f"- analytic floors at this grid: {res['floor_ratio_24_layers']:.3f}× with all 24 decoder layers, "
                     f"{res['floor_ratio_real_towers']:.3f}× with VLA-Adapter's real DINOv2-L + SigLIP-SO400M towers too; "
                     f"{res['floor_ratio_vla_adapter']:.3f}× for VLA-Adapter itself (224 px: 512 patches, real towers, 24 layers)")
    return "\n".join(lines)


def fmt_load(x) -> str:
    return " ".join(f"{v:.2f}" for v in x)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    opts, overrides = parse_args(sys.argv[1:] if argv is None else argv)
    res = measure(opts, overrides)
    print(markdown(res))
    if opts["out"]:
        out = Path(opts["out"])
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        print(f"\nwrote {out}")
    return res


if __name__ == "__main__":
    main()
