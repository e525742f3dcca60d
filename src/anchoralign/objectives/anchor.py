"""L_anchor: Vision-Language Anchoring against the frozen pretrained decoder.

Paper: L_anchor = mean over decoder layers u of ||H^S_u[m] − H^A_u[m]||_F², m = vision and
text positions. The anchor (teacher) is the pretrained backbone without its LM head, run on the
vision+text prefix (see "Anchor input" below for what feeds its decoder). Because attention is
causal and the appended action queries come last (left padding, base.py), the teacher runs on
the prefix only.

- Under LoRA the teacher is the same network with adapters disabled (no weight copy).
- Under full finetuning it is a frozen deep copy made at construction (i.e. of the
  pretrained weights) whose LM head is replaced by `nn.Identity()`.
- The teacher pass runs under `torch.no_grad()`: it builds no autograd graph.
- On CUDA it runs in bf16 (autocast) even when the student trains in fp32: a no-grad pass has
  no gradients to lose precision in; its outputs are cast back to the student's dtype.

Normalisation (documented choice): per layer the squared differences are summed over the
masked positions and hidden features and divided by (number of masked positions × d),
i.e. the element-wise MSE the appendix calls "layer-wise MSE distillation (L_mse)". The
paper's per-sample sum of squares is N·d times larger (≈ 5·10⁵ for 512+ tokens × 896), with
which λ_anchor = 0.1 would swamp L_action (~0.1); with the mean, λ_anchor = 0.1 puts the
term on the scale of the action loss. `reduction=sum` gives the per-sample sum of squares
(averaged over the batch) for users who want the paper's literal formula.

Anchor input (`input`):
- `teacher_towers` (the default config): the pretrained backbone's own vision towers and
  projector too (adapters disabled / frozen copy), so drift of LoRA'd towers is anchored;
  costs a no-grad vision pass. The paper's anchor "processes the same input batch (images, text)".
- `student_embeds`: the decoder alone, fed the student's prefix input embeddings. Cheaper, but
  under LoRA on every linear layer the towers' drift is invisible to it and its gradient reaches
  them through the student path: measured on the tiny VLM (500 steps), held-out VQA fell from
  41% to 2% and text-token CKA to 0.15, below a random-init model's 0.36 (BC: 41%, 0.83).
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import torch
from torch import nn

from anchoralign.models.backbones.base import BackboneOutput, VLMBackbone

ANCHOR_INPUTS = ("student_embeds", "teacher_towers")
REDUCTIONS = ("mean", "sum")


@dataclass
class AnchorResult:
    loss: torch.Tensor
    per_layer: torch.Tensor  # [L] detached


def _replace_module(root: nn.Module, target: nn.Module, new: nn.Module) -> bool:
    for name, mod in list(root.named_modules()):
        for child_name, child in list(mod.named_children()):
            if child is target:
                setattr(mod, child_name, new)
                return True
    return False


# Vision-side modules of the Prismatic composite: the decoder-only anchor never runs them.
VISION_MODULE_NAMES = ("vision_backbone", "projector")


def strip_for_anchor(backbone: VLMBackbone) -> None:
    """In place: drop what the decoder-only anchor never runs (LM head and input embeddings -> nn.Identity(), vision towers)."""
    lm = backbone.lm_head
    if not isinstance(lm, nn.Identity):
        _replace_module(backbone, lm, nn.Identity())
    # The teacher is fed the student's input embeddings, so it never looks a token up. With tied
    # embeddings the table IS the LM head's weight (Qwen2.5-0.5B: 151936 x 896 = 136M parameters):
    # replacing the LM head alone frees nothing while the table stays.
    dec = getattr(backbone, "decoder", None)
    emb = dec.get_input_embeddings() if isinstance(dec, nn.Module) and hasattr(dec, "get_input_embeddings") else None
    if isinstance(emb, nn.Module) and not isinstance(emb, nn.Identity):
        _replace_module(backbone, emb, nn.Identity())
    drop = getattr(backbone, "drop_vision_for_anchor", None)
    if callable(drop):
        drop()
        return
    for name in VISION_MODULE_NAMES:
        if isinstance(getattr(backbone, name, None), nn.Module):
            setattr(backbone, name, None)


class AnchorTeacher(nn.Module):
    """Runs the pretrained decoder on the student's prefix; never builds a graph."""

    def __init__(self, backbone: VLMBackbone, mode: str, input: str = "student_embeds"):
        super().__init__()
        if mode not in ("adapters_disabled", "frozen_copy"):
            raise ValueError(f"anchor mode must be adapters_disabled (LoRA) or frozen_copy (full finetuning), got '{mode}'")
        if input not in ANCHOR_INPUTS:
            raise ValueError(f"objective.anchor_input must be one of {ANCHOR_INPUTS}, got '{input}'")
        self.mode, self.input = mode, input
        if mode == "frozen_copy":
            teacher = copy.deepcopy(backbone)
            if input == "student_embeds":
                strip_for_anchor(teacher)
            else:  # the towers run, only the LM head goes
                lm = teacher.lm_head
                _replace_module(teacher, lm, nn.Identity())
            for p in teacher.parameters():
                p.requires_grad_(False)
            self.copy = teacher.eval()
            self._shared = None
        else:
            self.copy = None
            # Not a registered submodule: the student backbone belongs to the policy.
            object.__setattr__(self, "_shared", backbone)

    def train(self, mode: bool = True):  # the teacher stays in eval mode (no dropout)
        super().train(mode)
        if self.copy is not None:
            self.copy.eval()
        return self

    @torch.no_grad()
    def hidden_states(self, student: BackboneOutput, images=None, instructions=None) -> tuple[torch.Tensor, ...]:
        P = student.prefix_len
        with _teacher_precision(student.inputs_embeds):
            if self.copy is not None:
                hs = self._run(self.copy, student, P, images, instructions)
            else:
                with self._shared.adapters_disabled():
                    hs = self._run(self._shared, student, P, images, instructions)
        dtype = student.hidden_states[0].dtype
        return tuple(h if h.dtype == dtype else h.to(dtype) for h in hs)

    def _run(self, net: VLMBackbone, student: BackboneOutput, P: int, images, instructions):
        if self.input == "student_embeds":
            return tuple(net.decoder_hidden_states(
                student.inputs_embeds[:, :P].detach(), student.attention_mask[:, :P], student.position_ids[:, :P]))
        if images is None or instructions is None:
            raise ValueError("anchor_input=teacher_towers needs the batch's images and instructions")
        out = net(images, instructions, appended_embeds=None)
        hs = tuple(h[:, :P] for h in out.hidden_states)
        if hs[0].shape[1] != P:
            raise RuntimeError(f"teacher prefix has {hs[0].shape[1]} positions, student {P}: tokenisation differs")
        return hs


def _teacher_precision(x: torch.Tensor):
    """bf16 autocast for the teacher on CUDA unless an autocast is already on (Lightning's bf16-mixed)."""
    if x.is_cuda and not torch.is_autocast_enabled("cuda") and torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def anchor_loss(
    student: tuple[torch.Tensor, ...],
    teacher: tuple[torch.Tensor, ...],
    mask: torch.Tensor,
    layers: list[int] | None = None,
    reduction: str = "mean",
) -> AnchorResult:
    """student/teacher: per-layer [B, P, d] (student may be longer: it is cut to P); mask [B, P] bool."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"objective.anchor_reduction must be one of {REDUCTIONS}, got '{reduction}'")
    if len(student) != len(teacher):
        raise ValueError(f"student has {len(student)} decoder layers, anchor {len(teacher)}")
    idx = list(range(len(student))) if layers is None else list(layers)
    P = teacher[0].shape[1]
    m = mask[:, :P].to(teacher[0].dtype).unsqueeze(-1)  # [B, P, 1]
    d = teacher[0].shape[-1]
    denom = (m.sum() * d).clamp_min(1.0) if reduction == "mean" else float(mask.shape[0])
    per_layer = torch.stack([(((student[u][:, :P] - teacher[u]) ** 2) * m).sum() / denom for u in idx])
    return AnchorResult(loss=per_layer.mean(), per_layer=per_layer.detach())


def resolve_layers(spec, num_layers: int) -> list[int]:
    """`all` or a list of layer indices (negative from the end) -> sorted unique indices."""
    if spec is None or spec == "all":
        return list(range(num_layers))
    out = []
    for u in spec:
        u = int(u)
        if not -num_layers <= u < num_layers:
            raise ValueError(f"objective.anchor_layers has {u}, but the backbone has {num_layers} decoder layers")
        out.append(u % num_layers)
    if not out:
        raise ValueError("objective.anchor_layers is empty: use 'all' or a list of layer indices")
    return sorted(set(out))
