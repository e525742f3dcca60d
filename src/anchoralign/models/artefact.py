"""The policy artefact: one folder holding everything a trained policy needs to act, and the one
loader that eval, analysis, the VQA benchmark on a policy and the policy server all use.

    export/
      model.safetensors  every policy weight: the backbone with its LoRA adapters (kept unmerged, so
                         the pretrained VLM is still there with adapters off), action queries,
                         proprio projector, action head, align head (the anchor teacher is not policy)
      policy.json        `PolicySpec`: format, the backbone's architecture (`BackboneSpec`: a family
                         name and that family's config), the action head (a name in `HEADS` and its
                         arguments), the VLAPolicy arguments, chunk size, action dim, components
      processor.json     `ProcessorSpec`: cameras, image size, eval crop, proprio/action dims, label space
      norm_stats.json    q01/q99 bounds (proprio in, actions out)
      backbone/          the tokenizer (and Qwen2.5-VL's image processor)
      config.yaml        the resolved run config, for people and analyses (its dataset); never executed
      <component>/       optional extras (see "Components" below)

The no-VLM baseline (models/cnn_policy.py) is saved in the same layout without backbone/: its
policy.json is {"format": CNN_FORMAT, "cnn_policy": its CNNPolicyConfig}.

`load_policy(path)` reads such a folder on a machine that has never seen the pretrained weights:
the backbone is rebuilt from `policy.json` + `backbone/` and filled from the safetensors. It also
reads a Lightning `.ckpt` (torch.load with weights_only=True) and an export of the previous layout
(model.safetensors + config.yaml + meta.json); those two rebuild the backbone from the run config
through `build_backbone_from_run_config`, so they need the pretrained backbone where the config
points.

Safety: nothing read from a file is unpickled or executed. Files name families and heads from the
fixed tables below, never a `_target_`, module or class: a crafted config cannot import code. A
`.ckpt` that holds anything beyond tensors and plain containers is refused (`PolicyLoadError`).

Components (the hook for optional extras such as issue 19's FAST action tokenizer):
- the component's class has `save_pretrained(folder)` or `save(folder)`, and a classmethod
  `from_pretrained(folder)` or `load(folder)` that reads only data (JSON, safetensors; no pickle);
- register it once, here, in `COMPONENTS` (name -> "anchoralign.<module>:<Class>", the module at the
  models floor or below); `fast_tokenizer` -> `anchoralign.data.fast_tokenizer:FastTokenizer` is
  registered already;
- pass the object when exporting: ``save_policy(..., components={"fast_tokenizer": tok})`` (also
  `training.export.export_policy(..., components=...)`); it is written to ``export/fast_tokenizer/``
  and listed in policy.json;
- loading gives it back as ``load_policy(path).components["fast_tokenizer"]``. An export listing a
  component this install has not registered fails to load, naming it. From a `.ckpt`, a registered
  component stored in the module's payload under its name as a plain dict is rebuilt with the
  class's `from_dict` (training/module.py stores the FAST tokenizer so).
"""

from __future__ import annotations

import functools
import importlib
import inspect
import json
import math
import pickle
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch

from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import ACTION_DIM, CAMERAS, PROPRIO_DIM
from anchoralign.models.backbones.portable import BackboneSpec, build_backbone, describe_backbone, save_backbone_assets
from anchoralign.models.cnn_policy import CNNPolicyConfig, FiLMCNNPolicy
from anchoralign.models.heads import HEADS
from anchoralign.models.policy import VLAPolicy

FORMAT = "anchoralign.policy/1"
# The no-VLM baseline (models/cnn_policy.py): policy.json holds {"format": CNN_FORMAT, "cnn_policy": its
# CNNPolicyConfig as a dict}; the other files are the VLA export's, without backbone/.
CNN_FORMAT = "anchoralign.cnn_policy/1"
WEIGHTS_FILE = "model.safetensors"
POLICY_FILE = "policy.json"
PROCESSOR_FILE = "processor.json"
NORM_STATS_FILE = "norm_stats.json"
RUN_CONFIG_FILE = "config.yaml"
BACKBONE_DIR = "backbone"
EXPORT_FILES = (WEIGHTS_FILE, POLICY_FILE, PROCESSOR_FILE, NORM_STATS_FILE)
LEGACY_EXPORT_FILES = (WEIGHTS_FILE, RUN_CONFIG_FILE, NORM_STATS_FILE, "meta.json")
CKPT_KEY = "anchoralign"  # the LightningModule's payload key (training/module.py writes it under this name)

# Optional extras of an export: name -> "anchoralign.<module>:<Class>" (see the module docstring), or the
# class itself when registered at run time with `register_component`.
COMPONENTS: dict[str, Any] = {"fast_tokenizer": "anchoralign.data.fast_tokenizer:FastTokenizer"}

# Backbone builders a run config (a .ckpt payload, a legacy export) may name: `_target_` -> builder
# in models.backbones.factory. Anything else is refused rather than imported.
BACKBONE_BUILDERS = {
    "anchoralign.models.backbones.factory.tiny_vlm": "tiny_vlm",
    "anchoralign.models.backbones.factory.prismatic_qwen25": "prismatic_qwen25",
    "anchoralign.models.backbones.factory.qwen25_vl": "qwen25_vl",
    "anchoralign.models.backbones.factory.qwen25_vl_tiny": "qwen25_vl_tiny",
}
# VLAPolicy's keyword arguments (plain values; it validates them itself): what a spec may pass.
POLICY_ARGS = tuple(n for n in inspect.signature(VLAPolicy.__init__).parameters if n not in ("self", "backbone", "action_head"))


class PolicyLoadError(ValueError):
    """A checkpoint/export that cannot be loaded; the message says what is wrong and what to do."""


def register_component(name: str, target: str | type) -> None:
    """Make `export/<name>/` loadable: `target` = "anchoralign.<module>:<Class>" or the class."""
    if isinstance(target, str):
        mod, sep, cls = target.partition(":")
        if not sep or not cls or not mod.startswith("anchoralign."):
            raise ValueError(f"component target must be 'anchoralign.<module>:<Class>', got {target!r}")
    elif _method(target, "from_pretrained", "load") is None:
        raise ValueError(f"component class {target!r} has no from_pretrained(folder) / load(folder)")
    if not name.isidentifier():
        raise ValueError(f"component name must be an identifier (it names a folder), got {name!r}")
    COMPONENTS[name] = target


def _method(obj: Any, *names: str):
    for n in names:
        m = getattr(obj, n, None)
        if callable(m):
            return m
    return None


# ----------------------------------------------------------------------------- typed specs

def _head_name(target: str) -> str | None:
    for name, cls in HEADS.items():
        if target in (f"{cls.__module__}.{cls.__qualname__}", f"anchoralign.models.heads.{cls.__name__}", name):
            return name
    return None


@dataclass
class HeadSpec:
    name: str  # a key of models.heads.HEADS
    kwargs: dict[str, Any] = field(default_factory=dict)  # the head's constructor arguments (not vlm_dim/num_layers)

    def __post_init__(self) -> None:
        if self.name not in HEADS:
            raise PolicyLoadError(f"action head {self.name!r} is not one this package builds; known: {sorted(HEADS)}")

    def factory(self):
        return functools.partial(HEADS[self.name], **self.kwargs)

    @classmethod
    def from_config_node(cls, node: Mapping[str, Any]) -> "HeadSpec":
        """A `conf/action_head/*.yaml` node (resolved) -> spec, refusing unknown targets."""
        target = str(node.get("_target_", ""))
        name = _head_name(target)
        if name is None:
            raise PolicyLoadError(f"action_head._target_={target!r} is not a known head (known: "
                                  f"{[f'anchoralign.models.heads.{c.__name__}' for c in HEADS.values()]}); "
                                  "add new heads to models.heads.HEADS")
        return cls(name, {k: v for k, v in node.items() if not str(k).startswith("_")})


@dataclass
class PolicySpec:
    backbone: BackboneSpec
    head: HeadSpec
    policy: dict[str, Any]  # VLAPolicy keyword arguments (POLICY_ARGS)
    chunk_size: int
    action_dim: int
    components: list[str] = field(default_factory=list)
    format: str = FORMAT

    def __post_init__(self) -> None:
        unknown = set(self.policy) - set(POLICY_ARGS)
        if unknown:
            raise PolicyLoadError(f"unknown policy arguments {sorted(unknown)}; known: {list(POLICY_ARGS)}")

    def to_dict(self) -> dict[str, Any]:
        return {"format": self.format, "backbone": self.backbone.to_dict(), "head": asdict(self.head),
                "policy": dict(self.policy), "chunk_size": self.chunk_size, "action_dim": self.action_dim,
                "components": list(self.components)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "") -> "PolicySpec":
        if d.get("format") != FORMAT:
            raise PolicyLoadError(f"{source}: policy format {d.get('format')!r}, this install reads {FORMAT!r}; "
                                  "re-export the policy with this version")
        try:
            return cls(backbone=BackboneSpec.from_dict(dict(d["backbone"])), head=HeadSpec(**d["head"]),
                       policy=dict(d.get("policy") or {}), chunk_size=int(d["chunk_size"]),
                       action_dim=int(d["action_dim"]), components=list(d.get("components") or []), format=FORMAT)
        except (KeyError, TypeError, ValueError) as e:
            raise PolicyLoadError(f"{source}: malformed policy spec ({type(e).__name__}: {e})") from e


@dataclass
class ProcessorSpec:
    """What turns an observation into model inputs and the output back into env actions."""

    cameras: list[str]
    image_size: int | None  # square side the model sees; None = as given
    crop_area: float | None = None  # centre crop at eval matching the training random crop
    proprio_dim: int = PROPRIO_DIM
    action_dim: int = ACTION_DIM
    chunk_size: int = 8
    label_space: str = "raw"  # where direction labels are computed (training/module.LABEL_SPACES)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ProcessorSpec":
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LoadedPolicy:
    policy: VLAPolicy | FiLMCNNPolicy
    norm_stats: NormStats
    processor: ProcessorSpec
    source: str  # the path it came from
    kind: str  # export | checkpoint | legacy_export
    spec: PolicySpec | None = None  # exports of this format
    run_config: dict | None = None  # the resolved run config, when stored
    components: dict[str, Any] = field(default_factory=dict)
    global_step: int | None = None

    @property
    def meta(self) -> dict[str, Any]:
        """The processor as the dict `VLARolloutPolicy` and the analyses read."""
        return self.processor.to_dict()


# ----------------------------------------------------------------------------- saving

def _processor_from_meta(policy: VLAPolicy | FiLMCNNPolicy, meta: Mapping[str, Any]) -> ProcessorSpec:
    if isinstance(policy, FiLMCNNPolicy):
        n, proprio_dim, action_dim = policy.num_cameras, int(policy.config.proprio_dim), policy.action_dim
    else:
        n, proprio_dim = int(policy.backbone.num_cameras), int(policy.proprio_projector[0].in_features)
        action_dim = int(policy.action_head.action_dim)
    cams = list(meta.get("cameras") or CAMERAS[:n])
    if len(cams) != n:
        raise ValueError(f"meta names cameras {cams} but the backbone takes {n}")
    size = meta.get("image_size")
    crop = meta.get("crop_area")
    return ProcessorSpec(cameras=cams, image_size=None if size is None else int(size),
                         crop_area=float(crop) if crop and float(crop) < 1 else None,
                         proprio_dim=proprio_dim, action_dim=action_dim, chunk_size=int(policy.chunk_size),
                         label_space=str(meta.get("label_space", "raw")))


def save_policy(policy: VLAPolicy | FiLMCNNPolicy, out_dir: str | Path, run_config: Mapping[str, Any],
                norm_stats: NormStats | None, meta: Mapping[str, Any] | None = None,
                components: Mapping[str, Any] | None = None) -> Path:
    """Write the artefact. `run_config` is the resolved run config (its action_head/policy nodes
    name the head and its arguments); `meta` the DataModule's cameras/image_size/crop_area/label_space.
    A `FiLMCNNPolicy` (the no-VLM baseline) is written with its own spec (CNN_FORMAT)."""
    if norm_stats is None:
        raise ValueError("cannot export a policy without normalisation stats (the DataModule computes them in setup())")
    run_config = _plain(run_config) or {}
    if isinstance(policy, FiLMCNNPolicy):
        if components:
            raise ValueError(f"the CNN baseline's export takes no components (got {sorted(components)})")
        spec = {"format": CNN_FORMAT, "cnn_policy": policy.config.to_dict()}
        return _write_artefact(policy, Path(out_dir), spec, _processor_from_meta(policy, dict(meta or {})), norm_stats,
                               run_config)
    if "action_head" not in run_config:
        raise ValueError("the run config has no action_head node: pass the resolved config of the run")
    head = HeadSpec.from_config_node(run_config["action_head"])
    if not isinstance(policy.action_head, HEADS[head.name]):
        raise ValueError(f"the config names head {head.name!r} but the policy's head is {type(policy.action_head).__name__}")
    components = dict(components or {})
    for name, obj in components.items():
        if name not in COMPONENTS:
            raise ValueError(f"component {name!r} is not registered in models.artefact.COMPONENTS; register it so "
                             "the export can be loaded back (see the module docstring)")
        if _method(obj, "save_pretrained", "save") is None:
            raise ValueError(f"component {name!r} ({type(obj).__name__}) has no save_pretrained(folder) / save(folder)")
    # The run config's policy node is what built the policy (build_policy); the fields the instance
    # can tell are checked against it, so a hand-built policy with another config fails here, not on load.
    policy_args = {k: v for k, v in dict(run_config.get("policy") or {}).items()}
    unknown = set(policy_args) - set(POLICY_ARGS)
    if unknown:
        raise ValueError(f"the run config's policy node has unknown arguments {sorted(unknown)}; known: {list(POLICY_ARGS)}")
    actual = {"num_action_queries": policy.num_action_queries, "finetune": policy.finetune,
              "raw_features": policy.raw_features, "use_proprio": policy.use_proprio,
              "proprio_dim": int(policy.proprio_projector[0].in_features)}
    differ = {k: (policy_args[k], v) for k, v in actual.items() if k in policy_args and policy_args[k] != v}
    if differ:
        raise ValueError(f"the run config's policy node does not describe this policy (config vs policy: {differ})")
    spec = PolicySpec(backbone=describe_backbone(policy.backbone), head=head, policy={**policy_args, **actual},
                      chunk_size=int(policy.chunk_size), action_dim=int(policy.action_head.action_dim),
                      components=sorted(components))
    out = _write_artefact(policy, Path(out_dir), spec.to_dict(), _processor_from_meta(policy, dict(meta or {})),
                          norm_stats, run_config)
    save_backbone_assets(policy.backbone, out / BACKBONE_DIR)
    for name, obj in components.items():
        _method(obj, "save_pretrained", "save")(out / name)
    return out


def _write_artefact(policy: torch.nn.Module, out: Path, spec: dict, processor: ProcessorSpec, norm_stats: NormStats,
                    run_config: Mapping[str, Any]) -> Path:
    """The files every policy's export has: weights, policy.json, processor.json, norm stats, config.yaml."""
    from omegaconf import OmegaConf
    from safetensors.torch import save_model

    out.mkdir(parents=True, exist_ok=True)
    # save_model handles tied weights (Qwen's tied embeddings / LM head), save_file does not.
    save_model(policy, str(out / WEIGHTS_FILE))
    (out / POLICY_FILE).write_text(json.dumps(spec, indent=2))
    (out / PROCESSOR_FILE).write_text(json.dumps(processor.to_dict(), indent=2))
    norm_stats.save(out / NORM_STATS_FILE)
    OmegaConf.save(OmegaConf.create(run_config), out / RUN_CONFIG_FILE)
    return out


# ----------------------------------------------------------------------------- loading

def _plain(x: Any) -> Any:
    from omegaconf import DictConfig, ListConfig, OmegaConf

    return OmegaConf.to_container(x, resolve=True) if isinstance(x, (DictConfig, ListConfig)) else x


_ST_DTYPES = {"F64": torch.float64, "F32": torch.float32, "BF16": torch.bfloat16, "F16": torch.float16}


def _load_weights(policy: torch.nn.Module, file: Path) -> None:
    """Fill `policy` from safetensors, in the file's floating dtypes (a bf16 export stays bf16)."""
    from safetensors import safe_open
    from safetensors.torch import load_model

    try:
        with safe_open(str(file), framework="pt") as f:
            dtypes = {k: f.get_slice(k).get_dtype() for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types for a corrupt header
        raise PolicyLoadError(f"{file} is not a readable safetensors file ({e})") from e
    tensors = dict(policy.named_parameters(remove_duplicate=False))
    tensors.update(policy.named_buffers(remove_duplicate=False))
    for k, code in dtypes.items():
        t = tensors.get(k)
        want = _ST_DTYPES.get(code)
        if t is not None and want is not None and t.is_floating_point() and t.dtype != want:
            t.data = t.data.to(want)  # .data: tied parameters share the object, so both follow
    try:
        missing, unexpected = load_model(policy, str(file), strict=False)
    except RuntimeError as e:  # shape mismatches
        raise PolicyLoadError(f"{file} does not match the policy its spec describes: {e}") from e
    if missing or unexpected:
        raise PolicyLoadError(f"{file} does not match the policy its spec describes (missing {sorted(missing)[:5]}, "
                              f"unexpected {sorted(unexpected)[:5]})")


def _read_json(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PolicyLoadError(f"{path} is not readable JSON ({e})") from e
    if not isinstance(d, dict):
        raise PolicyLoadError(f"{path} must hold a JSON object")
    return d


def _check_action_dim(dim: int, source: str) -> None:
    if int(dim) != ACTION_DIM:
        raise PolicyLoadError(f"{source} predicts {dim}-D actions; this package's policies act in {ACTION_DIM}-D "
                              "[dx, dy, dz, droll, dpitch, dyaw, gripper]")


def _load_components(names, folder: Path) -> dict[str, Any]:
    out = {}
    for name in names:
        if name not in COMPONENTS:
            raise PolicyLoadError(f"{folder} has component {name!r}, which this install does not know (registered: "
                                  f"{sorted(COMPONENTS) or 'none'}); update anchoralign or register it in COMPONENTS")
        target = COMPONENTS[name]
        if isinstance(target, str):
            mod, _, cls = target.partition(":")
            target = getattr(importlib.import_module(mod), cls)
        out[name] = _method(target, "from_pretrained", "load")(folder / name)
    return out


def _cnn_from_dict(d: Any, source: str) -> FiLMCNNPolicy:
    if not isinstance(d, Mapping):
        raise PolicyLoadError(f"{source}: the CNN policy's config must be a JSON object")
    try:
        return FiLMCNNPolicy(CNNPolicyConfig.from_dict(d))
    except (TypeError, ValueError) as e:
        raise PolicyLoadError(f"{source}: malformed CNN policy config ({e})") from e


def _read_run_config(p: Path) -> dict | None:
    from omegaconf import OmegaConf

    if not (p / RUN_CONFIG_FILE).is_file():
        return None
    return OmegaConf.to_container(OmegaConf.load(p / RUN_CONFIG_FILE), resolve=False)  # plain data, never instantiated


def _load_export(p: Path) -> LoadedPolicy:
    raw = _read_json(p / POLICY_FILE)
    if raw.get("format") == CNN_FORMAT:
        policy = _cnn_from_dict(raw.get("cnn_policy"), str(p / POLICY_FILE))
        _check_action_dim(policy.action_dim, str(p))
        _load_weights(policy, p / WEIGHTS_FILE)
        return LoadedPolicy(policy.eval(), NormStats.load(p / NORM_STATS_FILE),
                            ProcessorSpec.from_dict(_read_json(p / PROCESSOR_FILE)), str(p), "export", None,
                            _read_run_config(p))
    spec = PolicySpec.from_dict(raw, source=str(p / POLICY_FILE))
    _check_action_dim(spec.action_dim, str(p))
    processor = ProcessorSpec.from_dict(_read_json(p / PROCESSOR_FILE))
    try:
        backbone = build_backbone(spec.backbone, p / BACKBONE_DIR)
    except (OSError, ValueError, TypeError) as e:
        raise PolicyLoadError(f"{p}: cannot rebuild the backbone from {POLICY_FILE} + {BACKBONE_DIR}/ ({e})") from e
    policy = VLAPolicy(backbone, spec.head.factory(), **spec.policy)
    _load_weights(policy, p / WEIGHTS_FILE)
    return LoadedPolicy(policy.eval(), NormStats.load(p / NORM_STATS_FILE), processor, str(p), "export", spec,
                        _read_run_config(p), _load_components(spec.components, p))


def build_backbone_from_run_config(node: Mapping[str, Any]):
    """A run config's `backbone` node through its builder in models.backbones.factory (the pretrained
    weights where the node points). Only the builders in BACKBONE_BUILDERS are called."""
    from anchoralign.models.backbones import factory

    node = dict(_plain(node) or {})
    target = str(node.pop("_target_", ""))
    if target not in BACKBONE_BUILDERS:
        raise PolicyLoadError(f"backbone._target_={target!r} is not a builder this loader calls; known: "
                              f"{sorted(BACKBONE_BUILDERS)}")
    extra = [k for k in node if str(k).startswith("_")]
    if extra:
        raise PolicyLoadError(f"backbone config has Hydra keys {extra} that this loader does not follow")
    try:
        return getattr(factory, BACKBONE_BUILDERS[target])(**node)
    except TypeError as e:
        raise PolicyLoadError(f"backbone config does not fit {target} ({e})") from e


def _policy_from_run_config(config: Mapping[str, Any] | None, source: str) -> VLAPolicy:
    config = _plain(config) or {}
    if "backbone" not in config or "action_head" not in config:
        raise PolicyLoadError(f"{source} carries no resolved run config (backbone/action_head); it was not written "
                              "by train.py: retrain, or export with anchoralign.training.export")
    head = HeadSpec.from_config_node(config["action_head"])
    policy_args = dict(config.get("policy") or {})
    unknown = set(policy_args) - set(POLICY_ARGS)
    if unknown:
        raise PolicyLoadError(f"{source}: unknown policy arguments {sorted(unknown)}; known: {list(POLICY_ARGS)}")
    return VLAPolicy(build_backbone_from_run_config(config["backbone"]), head.factory(), **policy_args)


def read_checkpoint(path: str | Path) -> dict:
    """A Lightning `.ckpt` through torch's weights-only unpickler: tensors and plain containers only.
    A file holding anything else (which could run code when unpickled) is refused."""
    p = Path(path)
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise PolicyLoadError(
            f"{p} holds objects outside torch's weights-only allowlist, so it is not loaded (unpickling it could run "
            f"code). Load the run's export/ folder instead, or re-save the checkpoint with plain data. Detail: "
            f"{str(e).splitlines()[0]}") from e
    except (RuntimeError, EOFError, OSError) as e:
        raise PolicyLoadError(f"{p} is not a readable torch checkpoint ({e})") from e
    if not isinstance(ckpt, dict):
        raise PolicyLoadError(f"{p} holds a {type(ckpt).__name__}, not a Lightning checkpoint dict")
    return ckpt


def _load_ckpt(p: Path) -> LoadedPolicy:
    ckpt = read_checkpoint(p)
    payload = ckpt.get(CKPT_KEY)
    if not isinstance(payload, dict):
        raise PolicyLoadError(f"{p} has no '{CKPT_KEY}' payload (config + norm stats): not an AnchorAlign checkpoint")
    if not payload.get("norm_stats"):
        raise PolicyLoadError(f"{p} carries no normalisation stats: it cannot de-normalise actions; retrain with "
                              "train.py or load its export/ folder")
    _check_action_dim(int(payload.get("action_dim", ACTION_DIM)), str(p))
    if payload.get("cnn_policy") is not None:  # the no-VLM baseline (training/cnn_module.py)
        policy = _cnn_from_dict(payload["cnn_policy"], str(p))
    else:
        policy = _policy_from_run_config(payload.get("config"), str(p))
    sd = {k[len("policy."):]: v for k, v in (ckpt.get("state_dict") or {}).items() if k.startswith("policy.")}
    missing, unexpected = policy.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise PolicyLoadError(f"{p}: weights do not match the config's policy (missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]})")
    meta = dict(payload.get("meta") or {})
    step = ckpt.get("global_step")
    return LoadedPolicy(policy.eval(), NormStats.from_dict(payload["norm_stats"]), _processor_from_meta(policy, meta),
                        str(p), "checkpoint", None, _plain(payload.get("config")), _payload_components(payload),
                        int(step) if isinstance(step, int) else None)


def _payload_components(payload: Mapping[str, Any]) -> dict[str, Any]:
    """Registered components the module stored in a .ckpt payload as plain dicts (`from_dict`)."""
    out = {}
    for name, target in COMPONENTS.items():
        d = payload.get(name)
        if not isinstance(d, dict):
            continue
        if isinstance(target, str):
            mod, _, cls = target.partition(":")
            target = getattr(importlib.import_module(mod), cls)
        from_dict = _method(target, "from_dict")
        if from_dict is not None:
            out[name] = from_dict(d)
    return out


def _load_legacy_export(p: Path) -> LoadedPolicy:
    from omegaconf import OmegaConf

    config = OmegaConf.to_container(OmegaConf.load(p / RUN_CONFIG_FILE), resolve=True)
    meta = _read_json(p / "meta.json")
    _check_action_dim(int(meta.get("action_dim", ACTION_DIM)), str(p))
    policy = _policy_from_run_config(config, str(p))
    _load_weights(policy, p / WEIGHTS_FILE)
    return LoadedPolicy(policy.eval(), NormStats.load(p / NORM_STATS_FILE), _processor_from_meta(policy, meta),
                        str(p), "legacy_export", None, config)


def is_policy_path(path: str | Path) -> bool:
    """A `.ckpt` file, a folder holding a policy export (either layout), or a run dir with export/."""
    p = Path(path).expanduser()
    if p.is_file():
        return p.suffix == ".ckpt"
    if p.is_dir() and not (p / WEIGHTS_FILE).exists() and (p / "export").is_dir():
        p = p / "export"
    return p.is_dir() and (p / WEIGHTS_FILE).is_file() and ((p / POLICY_FILE).is_file() or (p / "meta.json").is_file())


def load_policy(path: str | Path, device: str = "cpu") -> LoadedPolicy:
    """The one loader: an export folder (portable), a legacy export, a run directory (its export/),
    or a Lightning `.ckpt`."""
    p = Path(path).expanduser()
    if not p.exists():
        raise PolicyLoadError(f"{p} does not exist: pass an export/ folder of a train.py run or a Lightning .ckpt")
    if p.is_dir() and not (p / WEIGHTS_FILE).exists() and (p / "export" / WEIGHTS_FILE).is_file():
        p = p / "export"  # a run directory: its export is the default input
    if p.is_dir():
        if (p / POLICY_FILE).is_file():
            missing = [f for f in EXPORT_FILES if not (p / f).is_file()]
            if missing:
                raise PolicyLoadError(f"export folder {p} lacks {missing}; an export holds {list(EXPORT_FILES)} and "
                                      f"{BACKBONE_DIR}/ (written by train.py at the end of training)")
            lp = _load_export(p)
        elif (p / "meta.json").is_file():
            missing = [f for f in LEGACY_EXPORT_FILES if not (p / f).is_file()]
            if missing:
                raise PolicyLoadError(f"export folder {p} lacks {missing}")
            lp = _load_legacy_export(p)
        else:
            raise PolicyLoadError(f"export folder {p} lacks {[f for f in EXPORT_FILES if not (p / f).is_file()]}; "
                                  f"an export holds {list(EXPORT_FILES)} and {BACKBONE_DIR}/ (written by train.py)")
    else:
        lp = _load_ckpt(p)
    lp.policy.to(device)
    return lp


def checkpoint_step(path: str | Path) -> int:
    """The global step stored in a `.ckpt` (-1 when absent), read through the weights-only unpickler."""
    step = read_checkpoint(path).get("global_step", -1)
    return int(step) if isinstance(step, int) and not isinstance(step, bool) and math.isfinite(step) else -1
