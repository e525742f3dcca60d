"""The VLA policy: backbone + appended action queries + proprio projector + action head + align head.

One backbone pass per batch (the action queries appended last, left padding), then:
- the action head reads a `HeadContext` (per-layer raw and query states, final tokens, proprio);
- the align head reads h_pre = the final-norm state of the last instruction token (what the
  frozen LM head reads) through W_proj and the frozen LM head.

Finetuning arms (`finetune`):
- `lora`: the backbone's own LoRA adapters train (the backbone config sets rank/alpha);
- `full`: every backbone parameter trains except the LM head (if the LM head is tied to the
  input embeddings, those stay frozen too, so the LM head really is the pretrained one);
- `frozen`: nothing in the backbone trains and it runs without a graph (VLA-Adapter [Frozen]).

Knowledge Insulation (`insulate_action_head`, the Co-training + KI arm): the action head reads the
backbone's states through a stop-gradient, so L_action trains the head and never the backbone; the
backbone learns actions only as FAST tokens (`action_tokens` > 0 appends their rows to the LM
vocabulary, models/action_tokens.py), predicted through the LM head in the same pass: the FAST
inputs go after the action queries, which under causal attention never see them.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import torch
from torch import nn

from anchoralign.data.schema import ACTION_DIM, PROPRIO_DIM, Batch
from anchoralign.models.action_tokens import ActionTokenRows
from anchoralign.models.align_head import AlignHead
from anchoralign.models.backbones.base import BackboneOutput, VLMBackbone
from anchoralign.models.grounding import (
    GROUNDING_FEATURES,
    GROUNDING_SCALE,
    RELATIVE_FEATURES,
    LocatorConfig,
    OffsetLocator,
    TargetLocator,
    instruction_code,
)
from anchoralign.models.heads.base import ActionHead, HeadContext, HeadLoss
from anchoralign.models.seeding import own_seed

FINETUNE_MODES = ("lora", "full", "frozen")
RAW_FEATURES = ("vision", "vision_text")


@dataclass
class PolicyOutput:
    backbone: BackboneOutput  # per-layer hidden states, masks, embeddings
    head_context: HeadContext
    h_pre: torch.Tensor  # [B, d] final-norm state at the last instruction token
    align_logits: torch.Tensor  # [B, |V|] W_lm · W_proj · h_pre
    action: HeadLoss | None  # L_action when targets were given
    action_token_logits: torch.Tensor | None = None  # [B, E+1, V+n]: FAST token j scored at [:, j] (E FAST inputs given)


def has_lora(module: nn.Module) -> bool:
    return any("lora_" in n for n, _ in module.named_parameters())


class VLAPolicy(nn.Module):
    def __init__(
        self,
        backbone: VLMBackbone,
        action_head: Callable[..., ActionHead] | ActionHead,
        num_action_queries: int = 16,
        finetune: str = "lora",
        raw_features: str = "vision",
        proprio_dim: int = PROPRIO_DIM,
        use_proprio: bool = True,
        insulate_action_head: bool = False,
        action_tokens: int = 0,
        locator: dict | None = None,
    ):
        super().__init__()
        if finetune not in FINETUNE_MODES:
            raise ValueError(f"policy.finetune must be one of {FINETUNE_MODES}, got '{finetune}'")
        if raw_features not in RAW_FEATURES:
            raise ValueError(f"policy.raw_features must be one of {RAW_FEATURES}, got '{raw_features}'")
        if int(num_action_queries) < 1:
            raise ValueError(f"policy.num_action_queries must be >= 1, got {num_action_queries}")
        self.backbone = backbone
        self.finetune, self.raw_features, self.use_proprio = finetune, raw_features, bool(use_proprio)
        d = int(backbone.hidden_size)
        self.hidden_size = d
        self.action_queries = nn.Parameter(torch.randn(int(num_action_queries), d) * 0.02)
        self.proprio_projector = nn.Sequential(nn.Linear(proprio_dim, d), nn.GELU(), nn.Linear(d, d))
        self.action_head = action_head if isinstance(action_head, nn.Module) else self._build_head(action_head)
        if getattr(self.action_head, "action_dim", ACTION_DIM) != ACTION_DIM:
            raise ValueError(f"action head predicts {self.action_head.action_dim}-D actions; the project's actions are {ACTION_DIM}-D")
        self.align_head = AlignHead(d)
        self.insulate_action_head = bool(insulate_action_head)
        if int(action_tokens) < 0:
            raise ValueError(f"policy.action_tokens must be >= 0 (0: no FAST rows), got {action_tokens}")
        self.action_token_rows = ActionTokenRows(int(action_tokens), backbone.lm_head) if int(action_tokens) else None
        # The target locator (models/grounding.py) reads stop-gradient states: it never trains the
        # backbone, so every arm's backbone learns from the paper's losses alone.
        self.locator = self.offset_locator = None
        if locator is not None:
            lcfg = LocatorConfig(**dict(locator))
            if (lcfg.camera is not None or lcfg.refines) and raw_features != "vision":
                raise ValueError("policy.locator.camera / refine_camera point at one camera's vision tokens, which needs "
                                 f"policy.raw_features=vision (got {raw_features!r}); or set policy.locator.camera=null")
            cams = int(backbone.num_cameras)
            per_camera = getattr(backbone, "num_vision_tokens", None)  # fixed-resolution towers only (not Qwen2.5-VL)
            per_camera = None if per_camera is None else int(per_camera) // cams
            self.locator = TargetLocator(d, int(backbone.num_layers), lcfg, cams, per_camera)
            self.locator_projector = nn.Linear(len(GROUNDING_FEATURES) + len(RELATIVE_FEATURES) * lcfg.relative, d)
            if lcfg.relative:
                # the gripper's x/y bounds [q01, q99] of the run's proprio normalisation (rows), to read the raw
                # gripper position back out of the normalised proprio; NaN until set_proprio_bounds
                self.register_buffer("proprio_xy_bounds", torch.full((2, 2), float("nan")))
            if lcfg.refines:  # the wrist refinement of the first answer (models/grounding.py)
                self.offset_locator = OffsetLocator(d, int(backbone.num_layers), lcfg, cams, per_camera)
        self._set_trainable()

    # --- construction ---------------------------------------------------------------------
    def _build_head(self, factory: Callable[..., ActionHead]) -> ActionHead:
        target = getattr(factory, "func", factory)
        params = inspect.signature(target).parameters
        kw = {"vlm_dim": self.hidden_size}
        if "num_layers" in params and "num_layers" not in getattr(factory, "keywords", {}):
            kw["num_layers"] = int(self.backbone.num_layers)
        return factory(**kw)

    def _set_trainable(self) -> None:
        bb = self.backbone
        lora = has_lora(bb)
        if self.finetune == "lora" and not lora:
            raise ValueError("policy.finetune=lora but the backbone has no LoRA adapters: enable LoRA in the "
                             "backbone config, or use policy.finetune=full|frozen")
        if self.finetune == "full" and lora:
            raise ValueError("policy.finetune=full but the backbone carries LoRA adapters: disable LoRA in the backbone config")
        if self.finetune == "full":
            for p in bb.parameters():
                p.requires_grad_(True)
        elif self.finetune == "frozen":
            for p in bb.parameters():
                p.requires_grad_(False)
        # In every arm the LM head is the frozen pretrained one (L_align reads through it).
        for p in bb.lm_head.parameters():
            p.requires_grad_(False)
        # The locator learns only in the head warm-up, from rendered scenes (training/head_warmup.py
        # enables it there); in finetuning nothing would give it a gradient.
        for m in (self.locator, self.offset_locator):
            for p in ([] if m is None else m.parameters()):
                p.requires_grad_(False)

    @property
    def reads_locator_once(self) -> bool:
        """The locator reads an episode's first observation only (`policy.locator.read_at: first`): rollouts
        keep that answer until reset, training gives every frame its episode's."""
        return self.locator is not None and self.locator.cfg.read_at == "first"

    @property
    def refines_locator(self) -> bool:
        """The first answer is refined by the wrist camera's reading near the target (`policy.locator.refine_camera`)."""
        return self.offset_locator is not None

    def read_offset(self, out: BackboneOutput, ctx: HeadContext) -> torch.Tensor:
        """[B, 2] the OffsetLocator's reading of these frames (scaled): the target relative to the gripper."""
        return self.offset_locator.read(tuple(h.detach() for h in ctx.raw_states), self.instruction_code(out), ctx.raw_mask)

    def with_grounding(self, ctx: HeadContext, proprio: torch.Tensor, grounding: torch.Tensor) -> HeadContext:
        """`ctx` with another locator answer: the proprio token (what the head reads it through) rebuilt."""
        return replace(ctx, proprio=self.proprio_token(proprio.to(ctx.proprio.dtype), grounding), grounding=grounding)

    @property
    def chunk_size(self) -> int:
        return int(self.action_head.chunk_size)

    @property
    def num_action_queries(self) -> int:
        return int(self.action_queries.shape[0])

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def train(self, mode: bool = True):
        super().train(mode)
        if self.finetune == "frozen":
            self.backbone.eval()
        return self

    # --- forward --------------------------------------------------------------------------
    def encode(self, images: torch.Tensor, instructions: Sequence[str], proprio: torch.Tensor,
               extra_embeds: torch.Tensor | None = None,
               grounding: torch.Tensor | None = None) -> tuple[BackboneOutput, HeadContext, torch.Tensor]:
        """`extra_embeds` [B, E, d] go after the action queries (FAST inputs); the head never reads them.
        `grounding` [B, 5]: the locator's answer to use instead of reading these frames (its reading of
        the episode's first observation, with `locator.read_at: first`: models/rollout.py keeps it)."""
        B = images.shape[0]
        queries = self.action_queries.unsqueeze(0).expand(B, -1, -1)
        E = 0 if extra_embeds is None else int(extra_embeds.shape[1])
        if E:
            queries = torch.cat([queries, extra_embeds.to(queries.dtype)], dim=1)
        if self.finetune == "frozen":
            with torch.no_grad():
                out = self.backbone(images, instructions, appended_embeds=queries.detach())
            # Queries still learn nothing through a frozen backbone: as VLA-Adapter [Frozen],
            # only the head, proprio projector and align projection train.
        else:
            out = self.backbone(images, instructions, appended_embeds=queries)
        Q = self.num_action_queries
        if out.num_appended != Q + E:
            raise RuntimeError(f"backbone returned {out.num_appended} appended positions, expected {Q + E}")
        if self.raw_features == "vision":
            # Every sample has the same number of vision positions; gather them in order.
            nv = int(out.vision_mask[0].sum())
            idx = out.vision_mask.float().argsort(dim=1, descending=True, stable=True)[:, :nv]
            raw_mask = None
        else:
            keep = out.vision_mask | out.text_mask
            n = int(keep.sum(1).max())
            idx = keep.float().argsort(dim=1, descending=True, stable=True)[:, :n]
            raw_mask = torch.gather(keep, 1, idx)
        gidx = idx.unsqueeze(-1).expand(-1, -1, self.hidden_size)
        raw = tuple(torch.gather(h, 1, gidx) for h in out.hidden_states)
        T = out.final_hidden.shape[1]
        qs = tuple(h[:, T - E - Q : T - E] for h in out.hidden_states)
        tokens, tokens_mask = out.final_hidden[:, : T - E], out.attention_mask[:, : T - E].bool()
        if self.insulate_action_head:  # KI's stop-gradient: L_action stops at the head
            raw, qs, tokens = tuple(h.detach() for h in raw), tuple(h.detach() for h in qs), tokens.detach()
        g = grounding
        if g is not None and self.locator is None:
            raise ValueError("a locator answer (grounding) was passed, but this policy has no locator (policy.locator=null)")
        if g is None and self.locator is not None:
            g = self.locator.read(tuple(h.detach() for h in raw), self.instruction_code(out), raw_mask)
        ctx = HeadContext(raw_states=raw, raw_mask=raw_mask, query_states=qs, tokens=tokens,
                          tokens_mask=tokens_mask, proprio=self.proprio_token(proprio.to(out.final_hidden.dtype), g),
                          grounding=g)
        h_pre = out.final_hidden[torch.arange(B, device=images.device), out.last_text_index]
        return out, ctx, h_pre

    @staticmethod
    def instruction_code(out: BackboneOutput) -> torch.Tensor:
        """[B, d] what the locator reads of the instruction (models/grounding.py), detached."""
        return instruction_code(out.inputs_embeds.detach(), out.text_mask)

    @property
    def reads_answer_relative(self) -> bool:
        """The head reads the answer relative to the gripper too (`policy.locator.relative`)."""
        return self.locator is not None and self.locator.cfg.relative

    def set_proprio_bounds(self, q01, q99) -> None:
        """The run's proprio normalisation bounds (NormStats.proprio_q01 / proprio_q99): a relative reading
        (`policy.locator.relative`) un-normalises the gripper's x/y with them. Kept in the state dict, so
        checkpoints and exports carry them."""
        if not self.reads_answer_relative:
            return
        lo, hi = (torch.as_tensor(v, dtype=torch.float32).flatten()[:2] for v in (q01, q99))
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all() and (hi >= lo).all()):
            raise ValueError(f"the proprio bounds must be finite with q99 >= q01 on the gripper's x/y, got {lo.tolist()}, "
                             f"{hi.tolist()}")
        self.proprio_xy_bounds.copy_(torch.stack([lo, hi]).to(self.proprio_xy_bounds.device))

    def answer_features(self, proprio: torch.Tensor, grounding: torch.Tensor) -> torch.Tensor:
        """[B, 5 (+4)] what the head reads of the answer: GROUNDING_FEATURES, and with `policy.locator.relative`
        the RELATIVE_FEATURES. The gripper's x/y come from the normalised proprio, which is clipped at the
        bounds: beyond them (1 % of demo frames per side) the relative reading is short by the overshoot."""
        g = grounding.detach().to(proprio.dtype)
        if not self.reads_answer_relative:
            return g
        b = self.proprio_xy_bounds.to(proprio.dtype)
        if not torch.isfinite(b).all():
            raise RuntimeError("policy.locator.relative needs the run's proprio bounds: call policy.set_proprio_bounds("
                               "norm_stats.proprio_q01, norm_stats.proprio_q99) (training does it from the datamodule)")
        eef = ((proprio[:, :2] + 1) / 2 * (b[1] - b[0]) + b[0]) * GROUNDING_SCALE
        return torch.cat([g, g[:, 0:2] - eef, g[:, 3:5] - eef], dim=1)

    def proprio_token(self, proprio: torch.Tensor, grounding: torch.Tensor | None = None) -> torch.Tensor:
        """[B, 1, d]: the projected proprio, plus the projected locator answer (detached: L_action
        does not move the locator, which learns where things are from its own labels)."""
        p = self.proprio_projector(proprio).unsqueeze(1)
        if not self.use_proprio:
            p = torch.zeros_like(p)
        if grounding is not None:
            p = p + self.locator_projector(self.answer_features(proprio, grounding)).unsqueeze(1)
        return p

    def forward(self, batch: Batch, action_token_inputs: torch.Tensor | None = None,
                grounding: torch.Tensor | None = None) -> PolicyOutput:
        """`action_token_inputs` [B, E] FAST ids (teacher forcing: the chunk's tokens but the last); their
        logits come back for E + 1 targets, the first scored at the last action query. `grounding`: see
        `encode` (training passes each frame's episode-start answer when the locator reads at the start)."""
        extra = None
        if action_token_inputs is not None:
            if self.action_token_rows is None:
                raise ValueError("FAST token inputs given but the policy has no FAST rows: set policy.action_tokens")
            extra = self.action_token_rows.embed(action_token_inputs)
        out, ctx, h_pre = self.encode(batch.images, batch.instructions, batch.proprio, extra_embeds=extra,
                                      grounding=grounding)
        logits = self.align_head(h_pre, self.backbone.lm_head)
        act = self.action_head.loss(ctx, batch.actions, batch.action_is_pad) if batch.actions is not None else None
        tok_logits = None
        if extra is not None:
            n = extra.shape[1] + 1
            tok_logits = self.action_token_rows.logits(out.final_hidden[:, -n:], self.backbone.lm_head)
        return PolicyOutput(backbone=out, head_context=ctx, h_pre=h_pre, align_logits=logits, action=act,
                            action_token_logits=tok_logits)

    @torch.no_grad()
    def predict_actions(self, images: torch.Tensor, instructions: Sequence[str], proprio: torch.Tensor,
                        grounding: torch.Tensor | None = None) -> torch.Tensor:
        """[B, K, 7] normalised actions (gripper in [0, 1] as trained); `grounding`: see `encode`."""
        _, ctx, _ = self.encode(images, instructions, proprio, grounding=grounding)
        return self.action_head.predict(ctx)

    @torch.no_grad()
    def predict_direction(self, images: torch.Tensor, instructions: Sequence[str], proprio: torch.Tensor) -> torch.Tensor:
        """[B, |V|] align-head logits: the language reading of the pre-action state."""
        _, _, h_pre = self.encode(images, instructions, proprio)
        return self.align_head(h_pre, self.backbone.lm_head)


# --- building from a composed config (loading for rollouts: models/rollout.py) ------------------

def build_policy(cfg) -> VLAPolicy:
    """The policy of a composed run config (`backbone`, `action_head`, `policy` nodes)."""
    from hydra.utils import instantiate

    backbone = instantiate(cfg.backbone)
    # The modules made below (head, queries, locator) draw their initial weights from their own seed,
    # `warmup_seed` (conf/train.yaml; the run's seed unless set), so that they start the same whatever the
    # backbone drew: LoRA's A matrices consume the generator, the frozen arm's backbone does not, and
    # without this the frozen and LoRA arms began from different heads (their locators 1.79 vs 1.26 cm
    # held out on the same scenes). The global generator is restored after, so what draws from it later
    # (batch order, augmentation, dropout) still follows the run's seed.
    seed = cfg.get("warmup_seed")
    with own_seed(int(cfg.get("seed", 0) if seed is None else seed)):
        head = instantiate(cfg.action_head)
        return VLAPolicy(backbone, head, **dict(cfg.get("policy") or {}))

