"""`train.py`'s one function: validate the composed config, then dispatch on `cfg.task`.

- `task: policy` (default): finetune a VLA policy (training/train_policy.py).
- `task: pretrain_vlm`: pretrain the tiny VLM (training/pretrain_vlm.py, `+experiment=pretrain_vlm`).
- `task: cnn_policy`: the no-VLM baseline through the same pipeline (`+experiment=cnn_baseline`,
  models/cnn_policy.py).

Every check that can fail on the config alone runs here, before any data is collected or
any model is built, so a typo costs seconds, not a collection.
"""

from __future__ import annotations

import logging
from typing import Any

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

TASKS = ("policy", "pretrain_vlm", "cnn_policy")
# callbacks that read a VLM (its features, its answers): the no-VLM baseline has none
VLM_CALLBACKS = ("head_warmup", "vqa_retention")


class ConfigError(ValueError):
    """The composed config cannot train; the message names the key and what to set."""


def _get(cfg: DictConfig, key: str, default: Any = None) -> Any:
    v = OmegaConf.select(cfg, key, default=default)
    return v


def validate_policy_config(cfg: DictConfig) -> None:
    from anchoralign.models.heads import HEADS
    from anchoralign.models.policy import FINETUNE_MODES, RAW_FEATURES
    from anchoralign.objectives.ablations import ABLATIONS
    from anchoralign.training.module import ObjectiveConfig

    for node in ("data", "backbone", "action_head", "objective", "ablation", "trainer"):
        if _get(cfg, node) is None:
            raise ConfigError(f"the config has no '{node}' node; compose train.yaml (defaults list) or pass {node}=...")
    # action head: one of ours (Hydra already refuses an unknown `action_head=NAME`; this catches a bad _target_)
    target = str(_get(cfg, "action_head._target_", ""))
    known = {f"{c.__module__}.{c.__name__}" for c in HEADS.values()} | {f"anchoralign.models.heads.{c.__name__}" for c in HEADS.values()}
    if target not in known:
        raise ConfigError(f"unknown action head '{target}': use action_head=bridge_attention|flow_matching_dit|oft_mlp")
    # ablation
    abl = _get(cfg, "ablation.name")
    if abl not in ABLATIONS:
        raise ConfigError(f"unknown ablation '{abl}': use ablation=none|shuffle|scatter")
    # objective: λ >= 0, τ > 0, reduction and anchor input
    obj = OmegaConf.to_container(cfg.objective, resolve=True)
    try:
        ObjectiveConfig(**obj, ablation=abl)
    except TypeError as e:
        raise ConfigError(f"objective: {e}") from e
    except ValueError as e:
        raise ConfigError(str(e)) from e
    _check_optim_and_steps(cfg)
    # chunk size: the head's K must be the data's K
    k_head, k_data = _get(cfg, "action_head.chunk_size"), _get(cfg, "data.chunk_size")
    if k_head is None or k_data is None or int(k_head) != int(k_data):
        raise ConfigError(f"chunk size mismatch: action_head.chunk_size={k_head} but data.chunk_size={k_data}; "
                          "set both to the same K (the paper uses K=8)")
    if int(k_head) < 1:
        raise ConfigError(f"action_head.chunk_size must be >= 1, got {k_head}")
    # policy arm vs backbone LoRA
    pol = _get(cfg, "policy") or {}
    ft = pol.get("finetune", "lora")
    if ft not in FINETUNE_MODES:
        raise ConfigError(f"policy.finetune must be one of {FINETUNE_MODES}, got '{ft}'")
    if pol.get("raw_features", "vision") not in RAW_FEATURES:
        raise ConfigError(f"policy.raw_features must be one of {RAW_FEATURES}, got '{pol.get('raw_features')}'")
    # backbone.lora.enabled follows policy.finetune (train.yaml's lora_for_finetune); only an explicit
    # backbone.lora.enabled=... override can still contradict it
    lora_on = _get(cfg, "backbone.lora.enabled")
    if ft == "lora" and lora_on is False:
        raise ConfigError("policy.finetune=lora but backbone.lora.enabled=false: drop the backbone.lora.enabled override "
                          "(it follows policy.finetune) or use policy.finetune=full|frozen")
    if ft == "full" and lora_on:
        raise ConfigError("policy.finetune=full but backbone.lora.enabled=true: drop the backbone.lora.enabled override "
                          "(it follows policy.finetune)")
    if ft == "frozen" and float(obj.get("lambda_anchor", 0)) > 0:
        raise ConfigError("policy.finetune=frozen with objective.lambda_anchor > 0: a frozen backbone cannot drift; "
                          "set objective.lambda_anchor=0")
    if ft == "frozen" and float(obj.get("lambda_align", 0)) > 0:
        log.warning("policy.finetune=frozen: L_align only trains W_proj (the backbone is frozen)")
    if "oft_mlp" in target and int(pol.get("num_action_queries", 16)) < int(k_head):
        raise ConfigError(f"action_head=oft_mlp decodes one action per query: policy.num_action_queries "
                          f"({pol.get('num_action_queries')}) must be >= action_head.chunk_size ({k_head})")
    # co-training arms (+experiment=cotrain | cotrain_ki): what they need is in the config
    if float(obj.get("lambda_vqa", 0)) > 0:
        if _get(cfg, "cotrain") is None:
            raise ConfigError("objective.lambda_vqa > 0 but the config has no `cotrain` node (the VQA corpus): "
                              "use +experiment=cotrain")
        if ft == "frozen":
            raise ConfigError("objective.lambda_vqa > 0 with policy.finetune=frozen: VQA co-training would train nothing")
    if float(obj.get("lambda_fast", 0)) > 0:
        rows, vocab = int(pol.get("action_tokens", 0) or 0), _get(cfg, "fast.vocab_size")
        if vocab is None or rows < int(vocab):
            raise ConfigError(f"objective.lambda_fast > 0 needs a `fast` node and policy.action_tokens >= fast.vocab_size "
                              f"(got action_tokens={rows}, fast.vocab_size={vocab}); use +experiment=cotrain_ki")
    _check_replan(cfg, int(k_head))


def _check_optim_and_steps(cfg: DictConfig) -> None:
    from anchoralign.training.module import OptimConfig

    try:
        OptimConfig(**OmegaConf.to_container(cfg.optim, resolve=True))
    except (TypeError, ValueError) as e:
        raise ConfigError(f"optim: {e}") from e
    ms = _get(cfg, "trainer.max_steps")
    if ms is None or int(ms) < 1:
        raise ConfigError(f"trainer.max_steps must be >= 1 (training counts steps), got {ms}")


def _check_replan(cfg: DictConfig, k: int) -> None:
    ev = _get(cfg, "eval") or {}
    if cfg.get("eval_at_end") and ev.get("replan_every") is not None and not 1 <= int(ev["replan_every"]) <= k:
        raise ConfigError(f"eval.replan_every must be in [1, {k}] or null, got {ev['replan_every']}")


def validate_cnn_config(cfg: DictConfig) -> None:
    """`task: cnn_policy` (+experiment=cnn_baseline): the CNN's config, the data's K and size, no VLM callbacks."""
    from hydra.utils import get_class

    from anchoralign.models.cnn_policy import CNNPolicyConfig

    for node in ("data", "cnn_policy", "optim", "trainer"):
        if _get(cfg, node) is None:
            raise ConfigError(f"task=cnn_policy needs a '{node}' node; use +experiment=cnn_baseline")
    node = OmegaConf.to_container(cfg.cnn_policy, resolve=True)
    target = node.pop("_target_", None)
    if target is None or get_class(target) is not CNNPolicyConfig:
        raise ConfigError(f"cnn_policy._target_ must be anchoralign.models.cnn_policy.CNNPolicyConfig, got {target!r}")
    k, size = _get(cfg, "data.chunk_size"), _get(cfg, "data.image_size")
    if k is None or int(k) < 1:
        raise ConfigError(f"data.chunk_size must be >= 1, got {k}")
    if size is None:
        raise ConfigError("task=cnn_policy needs data.image_size (the CNN's input side; +experiment=cnn_baseline sets 64)")
    try:
        CNNPolicyConfig(**{**node, "chunk_size": int(k), "image_size": int(size)})
    except (TypeError, ValueError) as e:
        raise ConfigError(f"cnn_policy: {e}") from e
    on = [n for n in VLM_CALLBACKS if _get(cfg, f"callbacks.{n}") is not None]
    if on:
        raise ConfigError(f"callbacks {on} read a VLM and the CNN baseline has none: set "
                          + " ".join(f"callbacks.{n}=null" for n in on) + " (+experiment=cnn_baseline does)")
    _check_optim_and_steps(cfg)
    _check_replan(cfg, int(k))


def validate_config(cfg: DictConfig) -> str:
    task = cfg.get("task", "policy")
    if task not in TASKS:
        raise ConfigError(f"unknown task '{task}': use task=policy (default), +experiment=pretrain_vlm or "
                          "+experiment=cnn_baseline")
    if task == "policy":
        validate_policy_config(cfg)
    elif task == "cnn_policy":
        validate_cnn_config(cfg)
    return task


def main(cfg: DictConfig) -> dict:
    task = validate_config(cfg)
    if task == "pretrain_vlm":
        from anchoralign.training.pretrain_vlm import run_pretrain

        return run_pretrain(cfg)
    from anchoralign.training.train_policy import run_policy

    return run_policy(cfg)
