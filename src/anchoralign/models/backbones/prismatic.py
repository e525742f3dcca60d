"""The Prismatic-style composite VLM, VLA-Adapter's backbone (docs/design.md §6).

Two vision towers (transformers' DINOv2 and SigLIP) read every camera image; each returns the
output of its second-to-last block (`vision_feature_layer=-2`) without prefix tokens, and the two
are concatenated per patch as `[dino ‖ siglip]`. The fused-GELU MLP projector maps them into the
Qwen2 LM's embedding space. Module names follow OpenVLA's HF class after its key renames
(`vision_backbone.featurizer` = DINOv2, `vision_backbone.fused_featurizer` = SigLIP,
`projector.fc1..3`, `language_model`), so a Prismatic checkpoint maps onto them one to one.

Sequence per sample (LEFT padded, then the appended positions):
    [pad..] [tok0] [cam0 patches] [cam1 patches] ... [tok1 .. tok_{P-1}] [appended_0 .. appended_{Q-1}]
Patches go after the first prompt token as in VLA-Adapter (`_build_multimodal_attention`).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from transformers import (
    Dinov2Config,
    Dinov2Model,
    Dinov2WithRegistersConfig,
    Dinov2WithRegistersModel,
    Qwen2Config,
    Qwen2ForCausalLM,
    SiglipVisionConfig,
    SiglipVisionModel,
)

from .base import BackboneOutput, VLMBackbone, append_embeds, left_pad_positions, run_decoder
from .prompting import PromptTemplate
from .tokenizer import load_tokenizer
from .weights import load_checked_state_dict, read_safetensors, write_safetensors

# DINOv2: ImageNet statistics; SigLIP: 0.5/0.5 (preprocessor_config.json of the Prismatic ckpt).
DINO_MEAN = (0.485, 0.456, 0.406)
DINO_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
TOKENIZER_DIR = "tokenizer"
FAMILY = "prismatic"


@dataclass
class PrismaticConfig:
    dino: dict[str, Any]  # Dinov2Config kwargs; num_register_tokens > 0 selects Dinov2WithRegisters
    siglip: dict[str, Any]  # SiglipVisionConfig kwargs
    llm: dict[str, Any]  # Qwen2Config kwargs
    num_cameras: int = 2
    image_size: int = 224
    vision_feature_layer: int = -2  # hidden_states index in both towers; -2 = second-to-last block
    # Apply each tower's final LayerNorm to that block's output (Prismatic: off). For towers trained
    # from scratch it pins the feature scale: without it the first tiny VLM's tower outputs grew from
    # norm ~8 to ~65 in pretraining and its projected patches to ~800 (token embeddings: ~1).
    vision_feature_norm: bool = False
    prompt_style: str = "qwen"
    resize_mode: str = "bicubic"
    camera_names: list[str] = field(default_factory=lambda: ["front", "wrist"])
    # k > 1: each k x k block of neighbouring patches is concatenated into one vector before the
    # projector (Qwen2-VL's patch merger), so the LM gets 1/k^2 as many vision tokens. Prismatic: 1.
    projector_merge: int = 1
    # Early convolutions before each tower (Xiao et al. 2021, "Early Convolutions Help Transformers
    # See Better"): one stage per entry, a stride-2 and a stride-1 3x3 conv with GroupNorm + GELU, of
    # that many channels. The tower then patchifies the stem's feature map (its config's image_size =
    # image_size / 2**len(conv_stem), num_channels = conv_stem[-1]). From scratch at 64 px a linear
    # patch embedding cannot tell a mug from a can (the towers' shape probe); real backbones: None.
    conv_stem: list[int] | None = None
    # Two coordinate channels (x, y in [-1, 1]) appended to the stem's input (CoordConv; FiLM on CLEVR):
    # the tokens carry where they are as features, which spatial questions and the policy compare.
    coord_channels: bool = False

    @property
    def tower_image_size(self) -> int:
        """The size of the map each tower patchifies: the image, or the conv stem's output."""
        return self.image_size // 2 ** len(self.conv_stem or ())

    def dino_config(self):
        kw = dict(self.dino)
        if kw.get("num_register_tokens", 0) > 0:
            return Dinov2WithRegistersConfig(**kw)
        kw.pop("num_register_tokens", None)
        return Dinov2Config(**kw)

    def siglip_config(self) -> SiglipVisionConfig:
        return SiglipVisionConfig(**{"vision_use_head": False, **self.siglip})

    def llm_config(self) -> Qwen2Config:
        return Qwen2Config(**self.llm)

    def to_dict(self) -> dict:
        return {"family": FAMILY, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "PrismaticConfig":
        d = {k: v for k, v in d.items() if k not in ("family",)}
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown PrismaticConfig fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


class PrismaticVisionBackbone(nn.Module):
    """DINOv2 (`featurizer`) and SigLIP (`fused_featurizer`) fused per patch along features."""

    def __init__(self, config: PrismaticConfig):
        super().__init__()
        dcfg, scfg = config.dino_config(), config.siglip_config()
        stem = list(config.conv_stem or ())
        if stem and config.image_size % 2 ** len(stem):
            raise ValueError(f"image_size={config.image_size} is not divisible by the conv stem's stride {2 ** len(stem)}")
        for name, c in (("dino", dcfg), ("siglip", scfg)):
            if c.image_size != config.tower_image_size:
                raise ValueError(f"{name} image_size={c.image_size} differs from the size it sees, {config.tower_image_size} "
                                 f"(image_size={config.image_size}, conv stem {stem or 'none'})")
            if stem and c.num_channels != stem[-1]:
                raise ValueError(f"{name} num_channels={c.num_channels} must equal the conv stem's last width {stem[-1]}")
        if dcfg.patch_size != scfg.patch_size:
            raise ValueError(f"dino patch {dcfg.patch_size} != siglip patch {scfg.patch_size}: patches cannot be fused")
        self.featurizer = (Dinov2WithRegistersModel if isinstance(dcfg, Dinov2WithRegistersConfig) else Dinov2Model)(dcfg)
        self.fused_featurizer = SiglipVisionModel(scfg)
        # one stem per tower: each tower keeps its own image features, as the two pretrained towers do
        self.featurizer_stem = ConvStem(stem, config.coord_channels) if stem else None
        self.fused_featurizer_stem = ConvStem(stem, config.coord_channels) if stem else None
        self._stem_cache = FrozenPassCache()
        self.feature_layer = config.vision_feature_layer
        self.feature_norm = config.vision_feature_norm
        self.image_size = config.image_size
        self.resize_mode = config.resize_mode
        self.dino_prefix = 1 + getattr(dcfg, "num_register_tokens", 0)  # CLS + registers are dropped
        self.num_patches = (config.tower_image_size // dcfg.patch_size) ** 2
        self.embed_dim = dcfg.hidden_size + scfg.hidden_size
        self.register_buffer("dino_mean", torch.tensor(DINO_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("dino_std", torch.tensor(DINO_STD).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("siglip_mean", torch.tensor(SIGLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("siglip_std", torch.tensor(SIGLIP_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """[M, 3, H, W] in [0, 1] -> [M, num_patches, dino_dim + siglip_dim]."""
        if pixels.shape[-2:] != (self.image_size, self.image_size):
            # resize-naive (Prismatic's image_resize_strategy); antialias only helps when shrinking
            pixels = F.interpolate(
                pixels, size=(self.image_size, self.image_size), mode=self.resize_mode, align_corners=False,
                antialias=self.resize_mode in ("bilinear", "bicubic"),
            ).clamp(0, 1)
        dtype = self.featurizer.embeddings.patch_embeddings.projection.weight.dtype
        if self.featurizer_stem is not None:
            d_in, s_in = self._stem_maps(pixels, dtype)
        else:
            d_in = ((pixels - self.dino_mean) / self.dino_std).to(dtype)
            s_in = ((pixels - self.siglip_mean) / self.siglip_std).to(dtype)
        d = self.featurizer(pixel_values=d_in, output_hidden_states=True).hidden_states[self.feature_layer]
        s = self.fused_featurizer(pixel_values=s_in, output_hidden_states=True).hidden_states[self.feature_layer]
        if self.feature_norm:
            d, s = self.featurizer.layernorm(d), self.fused_featurizer.post_layernorm(s)
        return torch.cat([d[:, self.dino_prefix :], s], dim=-1)

    def _stem_maps(self, pixels: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Both stems' maps of `pixels`. Under LoRA the convs carry no adapters and stay frozen, so the
        anchor teacher's tower pass (adapters disabled) would recompute exactly the student's stem maps
        of the same batch (the stems' convolutions were ~22 % of a 128 px training step in a CPU
        profile, student and teacher together): `FrozenPassCache` keeps them."""
        stems = (self.featurizer_stem, self.fused_featurizer_stem)

        def run():
            return (self.featurizer_stem(((pixels - self.dino_mean) / self.dino_std).to(dtype)),
                    self.fused_featurizer_stem(((pixels - self.siglip_mean) / self.siglip_std).to(dtype)))

        return self._stem_cache(pixels, [p for m in stems for p in m.parameters()], run, extra=(dtype, self.training))


class FrozenPassCache:
    """One-entry memo of a frozen module's output on the same input tensor.

    Keyed on the input's storage, version (in-place writes bump it), shape and stride, and on the
    parameters' versions (a state-dict load writes them in place) plus `extra`. It keeps a reference
    to the input so its storage cannot be freed and reused by another batch while it is the key.
    Trainable parameters never cache (their outputs carry a graph and change every step). Not module
    state: nothing of it is saved or moved with the module.
    """

    def __init__(self):
        self._entry = None

    def __call__(self, x: torch.Tensor, params, compute, extra=()):
        params = list(params)
        if any(p.requires_grad for p in params):
            self._entry = None
            return compute()
        key = (x.data_ptr(), x._version, tuple(x.shape), x.stride(), x.device, tuple(p._version for p in params), extra)
        if self._entry is not None and self._entry[0] == key:
            return self._entry[2]
        out = compute()
        out = tuple(o.detach() for o in out) if isinstance(out, tuple) else out.detach()
        self._entry = (key, x, out)
        return out


class ConvStem(nn.Module):
    """[M, 3, H, W] -> [M, widths[-1], H / 2**len(widths), W / 2**len(widths)]: per stage a stride-2 and
    a stride-1 3x3 conv, each with GroupNorm and GELU (GroupNorm: batch statistics would couple the
    cameras and scenes of a batch, and a policy's batch of one). Optional CoordConv channels."""

    def __init__(self, widths: Sequence[int], coord_channels: bool = False):
        super().__init__()
        if not widths or any(int(w) < 1 for w in widths):
            raise ValueError(f"conv_stem widths must be positive integers, got {list(widths)}")
        self.coord_channels = coord_channels
        layers: list[nn.Module] = []
        c = 3 + (2 if coord_channels else 0)
        for w in widths:
            for stride in (2, 1):
                layers += [nn.Conv2d(c, int(w), 3, stride=stride, padding=1, bias=False),
                           nn.GroupNorm(math.gcd(8, int(w)), int(w)), nn.GELU()]
                c = int(w)
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.coord_channels:
            m, _, h, w = x.shape
            ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype).view(1, 1, h, 1).expand(m, 1, h, w)
            xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype).view(1, 1, 1, w).expand(m, 1, h, w)
            x = torch.cat([x, xs, ys], dim=1)
        return self.layers(x)


class FusedGELUMLPProjector(nn.Module):
    """Prismatic's "fused-gelu-mlp": Linear(D, 4D) -> GELU -> Linear(4D, d) -> GELU -> Linear(d, d)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(F.gelu(self.fc2(F.gelu(self.fc1(x)))))


@dataclass
class _Assembled:
    inputs_embeds: torch.Tensor
    attention_mask: torch.Tensor
    position_ids: torch.Tensor
    vision_mask: torch.Tensor
    text_mask: torch.Tensor
    appended_mask: torch.Tensor
    token_pos: torch.Tensor  # [B, Lt] sequence position of each (left-padded) token
    token_ids: torch.Tensor  # [B, Lt] left-padded ids


class PrismaticBackbone(VLMBackbone):
    def __init__(self, config: PrismaticConfig, tokenizer):
        super().__init__()
        self.config = config
        self._tokenizer = tokenizer
        self.prompt = PromptTemplate(style=config.prompt_style)
        self.vision_backbone = PrismaticVisionBackbone(config)
        lcfg = config.llm_config()
        if len(tokenizer) > lcfg.vocab_size:
            raise ValueError(f"tokenizer has {len(tokenizer)} tokens but the LLM vocab_size is {lcfg.vocab_size}")
        k = int(config.projector_merge)
        grid = math.isqrt(self.vision_backbone.num_patches)
        if k < 1 or grid % k:
            raise ValueError(f"projector_merge={config.projector_merge} must be >= 1 and divide the {grid}x{grid} patch grid")
        self.merge = k
        self.projector = FusedGELUMLPProjector(self.vision_backbone.embed_dim * k * k, lcfg.hidden_size)
        self._patch_cache = FrozenPassCache()
        self.language_model = Qwen2ForCausalLM(lcfg)
        self.hidden_size = lcfg.hidden_size
        self.num_layers = lcfg.num_hidden_layers
        self.num_cameras = config.num_cameras
        self.camera_names = list(config.camera_names)
        self.pad_id = tokenizer.pad_token_id
        self.end_id = tokenizer.convert_tokens_to_ids(self.prompt.end_token)
        if self.end_id is None or self.end_id == tokenizer.unk_token_id:
            raise ValueError(f"tokenizer lacks the end-of-turn token {self.prompt.end_token!r}")

    # --- sizes -----------------------------------------------------------------------
    @property
    def num_vision_tokens(self) -> int:
        return self.num_cameras * self.vision_backbone.num_patches // self.merge**2

    @property
    def lm_head(self) -> nn.Module:
        return self.language_model.lm_head

    @property
    def decoder(self) -> nn.Module:
        """The Qwen2 decoder without LM head (what the anchor runs)."""
        return self.language_model.model

    # --- inputs ----------------------------------------------------------------------
    def embed_images(self, images: torch.Tensor) -> torch.Tensor:
        """[B, N_cam, 3, H, W] -> projected patches [B, N_cam * P, d] (camera order kept).

        With the vision side frozen and without adapters (`lora.scope=decoder`, or the frozen arm),
        the anchor teacher's pass over the same batch reuses the student's patches: the towers run
        once per step."""
        def run():
            b, n = images.shape[:2]
            feats = self.merge_patches(self.vision_backbone(images.flatten(0, 1)))
            return self.projector(feats).reshape(b, n * feats.shape[1], -1)

        vision = (self.vision_backbone, self.projector)
        if any("lora_" in name for m in vision for name, _ in m.named_parameters()):
            return run()  # adapters on or off change the output without a parameter write
        return self._patch_cache(images, [p for m in vision for p in m.parameters()], run, extra=(self.training,))

    def merge_patches(self, feats: torch.Tensor) -> torch.Tensor:
        """[M, g*g, D] row-major patches -> [M, (g/k)^2, k*k*D], each k x k block concatenated
        (row-major within the block); the identity for k = 1."""
        k = self.merge
        if k == 1:
            return feats
        m, p, d = feats.shape
        g = math.isqrt(p)
        x = feats.reshape(m, g // k, k, g // k, k, d).permute(0, 1, 3, 2, 4, 5)
        return x.reshape(m, (g // k) ** 2, k * k * d)

    def _encode(self, texts: Sequence[str]) -> list[list[int]]:
        return [self._tokenizer(t, add_special_tokens=False)["input_ids"] for t in texts]

    def _assemble(
        self, patches: torch.Tensor, token_lists: Sequence[Sequence[int]], appended: torch.Tensor | None
    ) -> _Assembled:
        b, nv, d = patches.shape
        dev = patches.device
        lens = torch.tensor([len(t) for t in token_lists], device=dev)
        if int(lens.min()) < 1:
            raise ValueError("every prompt needs at least one token")
        lt = int(lens.max())
        ids = torch.full((b, lt), self.pad_id, dtype=torch.long, device=dev)
        for i, t in enumerate(token_lists):
            ids[i, lt - len(t) :] = torch.tensor(t, dtype=torch.long, device=dev)
        pads = lt - lens  # [B]
        j = torch.arange(lt, device=dev).expand(b, lt)
        tok_pos = j + nv * (j > pads[:, None])  # tokens after the first real one shift by Nv
        vis_pos = pads[:, None] + 1 + torch.arange(nv, device=dev)
        tok_emb = self.language_model.get_input_embeddings()(ids)
        length = lt + nv
        rows = torch.arange(b, device=dev)[:, None]
        seq = tok_emb.new_zeros(b, length, d)
        seq = seq.index_put((rows.expand(b, lt), tok_pos), tok_emb)
        seq = seq.index_put((rows.expand(b, nv), vis_pos), patches.to(seq.dtype))
        attn = (torch.arange(length, device=dev)[None] >= pads[:, None]).long()
        vision = torch.zeros(b, length, dtype=torch.bool, device=dev)
        vision[rows, vis_pos] = True
        seq, attn, vision, app = append_embeds(seq, attn, vision, appended)
        text = attn.bool() & ~vision & ~app
        return _Assembled(seq, attn, left_pad_positions(attn), vision, text, app, tok_pos, ids)

    # --- the one forward pass ----------------------------------------------------------
    def forward(
        self,
        images: torch.Tensor,
        instructions: Sequence[str],
        appended_embeds: torch.Tensor | None = None,
    ) -> BackboneOutput:
        self.check_images(images, len(instructions))
        patches = self.embed_images(images)
        tokens = self._encode([self.prompt.action_prompt(s) for s in instructions])
        a = self._assemble(patches, tokens, appended_embeds)
        layers, final = self._decode(a.inputs_embeds, a.attention_mask, a.position_ids)
        q = int(a.appended_mask[0].sum())
        last_text = torch.full((len(instructions),), a.inputs_embeds.shape[1] - q - 1, dtype=torch.long, device=final.device)
        return BackboneOutput(
            hidden_states=layers,
            final_hidden=final,
            inputs_embeds=a.inputs_embeds,
            attention_mask=a.attention_mask,
            position_ids=a.position_ids,
            vision_mask=a.vision_mask,
            text_mask=a.text_mask,
            appended_mask=a.appended_mask,
            last_text_index=last_text,
        )

    def _decode(self, embeds, attention_mask, position_ids):
        return run_decoder(self.decoder, self.decoder.layers, embeds, attention_mask, position_ids)

    def decoder_hidden_states(self, inputs_embeds, attention_mask, position_ids) -> tuple[torch.Tensor, ...]:
        return self._decode(inputs_embeds, attention_mask, position_ids)[0]

    # --- language ----------------------------------------------------------------------
    def answer_loss(self, images, questions, answers) -> torch.Tensor:
        if len(questions) != len(answers):
            raise ValueError(f"{len(questions)} questions but {len(answers)} answers")
        self.check_images(images, len(questions))
        prompts = self._encode([self.prompt.question_prompt(q) for q in questions])
        targets = self._encode([self.prompt.answer_text(a) for a in answers])
        a = self._assemble(self.embed_images(images), [p + t for p, t in zip(prompts, targets)], None)
        _, final = self._decode(a.inputs_embeds, a.attention_mask, a.position_ids)
        # position predicting token k is the sequence position of token k-1
        lt = a.token_ids.shape[1]
        sel_b, sel_pos, sel_tgt = [], [], []
        for i, t in enumerate(targets):
            cols = torch.arange(lt - len(t), lt, device=final.device)
            sel_b.append(torch.full_like(cols, i))
            sel_pos.append(a.token_pos[i, cols - 1])
            sel_tgt.append(a.token_ids[i, cols])
        sel_b, sel_pos, sel_tgt = torch.cat(sel_b), torch.cat(sel_pos), torch.cat(sel_tgt)
        logits = self.lm_head(final[sel_b, sel_pos]).float()
        return F.cross_entropy(logits, sel_tgt)

    def packed_answer_loss(
        self, images: torch.Tensor, questions: Sequence[Sequence[str]], answers: Sequence[Sequence[str]],
        weighting: str = "token", patches: torch.Tensor | None = None, return_states: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`answer_loss` for many questions per image set, computed in one sequence per image set.

        Each sequence holds the shared prefix [tok0][patches] once, then every question+answer
        segment with the positions it would have alone; a block mask lets each segment see only the
        prefix and itself. The loss therefore equals `answer_loss` on the flattened (images, question,
        answer) list, at a fraction of the cost (vision towers once per image set, prefix once).
        `weighting="question"` averages per question first, so a long caption counts as much as a
        one-word answer (with "token", captions carry most of the loss). `patches` is
        `embed_images(images)` when the caller has it already (pretraining's dense vision loss).
        `return_states=True` returns (loss, states, question): the final hidden state [T, d] at every
        position that predicts an answer token (its last prompt token, then each answer token but the
        end), and which question [T] it belongs to, questions numbered in order, image set by image set
        (pretraining's referent loss reads these).
        """
        if weighting not in ("token", "question"):
            raise ValueError(f"weighting must be 'token' or 'question', got {weighting!r}")
        s_n = len(questions)
        if len(answers) != s_n:
            raise ValueError(f"{s_n} question lists but {len(answers)} answer lists")
        self.check_images(images, s_n)
        patches = self.embed_images(images) if patches is None else patches
        nv, d = patches.shape[1], patches.shape[2]
        dev = patches.device
        flat_ids, seq_rows, seq_cols = [], [], []
        seg_ids, positions, lengths = [], [], []
        tgt_rows, tgt_from, tgt_ids, tgt_w = [], [], [], []
        tgt_question: list[int] = []  # which question (numbered over all image sets) each target is of
        n_before = 0  # questions in the image sets before this one
        tok0 = []
        for s in range(s_n):
            if len(questions[s]) != len(answers[s]) or not questions[s]:
                raise ValueError(f"image set {s}: {len(questions[s])} questions, {len(answers[s])} answers")
            ids, seg, pos = [], [], []
            for k, (q, a) in enumerate(zip(questions[s], answers[s])):
                p = self._encode([self.prompt.question_prompt(q)])[0]
                t = self._encode([self.prompt.answer_text(a)])[0]
                if len(p) < 2:
                    raise ValueError(f"question prompt {q!r} is too short to pack")
                if k == 0:
                    tok0.append(p[0])
                elif p[0] != tok0[-1]:
                    raise ValueError("packed questions must share their first prompt token")
                body = p[1:] + t
                start = 1 + nv + len(ids)  # sequence index of body[0]
                for j in range(len(p) - 1, len(body)):  # answer tokens, predicted by their predecessor
                    tgt_rows.append(s)
                    tgt_from.append(start + j - 1)
                    tgt_ids.append(body[j])
                    tgt_w.append(1.0 / len(t))
                    tgt_question.append(n_before + k)
                ids += body
                seg += [k] * len(body)
                pos += list(range(nv + 1, nv + 1 + len(body)))
            n_before += len(questions[s])
            flat_ids += ids
            seq_rows += [s] * len(ids)
            seq_cols += list(range(1 + nv, 1 + nv + len(ids)))
            seg_ids.append(seg)
            positions.append(pos)
            lengths.append(1 + nv + len(ids))
        length = max(lengths)
        emb = self.language_model.get_input_embeddings()
        seq = patches.new_zeros(s_n, length, d)
        seq = seq.index_put((torch.arange(s_n, device=dev), torch.zeros(s_n, dtype=torch.long, device=dev)),
                            emb(torch.tensor(tok0, device=dev)))
        rows = torch.arange(s_n, device=dev)[:, None].expand(s_n, nv)
        seq = seq.index_put((rows, 1 + torch.arange(nv, device=dev).expand(s_n, nv)), patches)
        seq = seq.index_put((torch.tensor(seq_rows, device=dev), torch.tensor(seq_cols, device=dev)),
                            emb(torch.tensor(flat_ids, device=dev)))
        # segment id per position: -1 prefix, k segment, -2 padding
        seg_t = torch.full((s_n, length), -2, dtype=torch.long)
        pos_t = torch.zeros(s_n, length, dtype=torch.long)
        for s in range(s_n):
            seg_t[s, : 1 + nv] = -1
            seg_t[s, 1 + nv : lengths[s]] = torch.tensor(seg_ids[s])
            pos_t[s, : 1 + nv] = torch.arange(1 + nv)
            pos_t[s, 1 + nv : lengths[s]] = torch.tensor(positions[s])
        seg_t, pos_t = seg_t.to(dev), pos_t.to(dev)
        i = torch.arange(length, device=dev)
        causal = i[None, :, None] >= i[None, None, :]
        same = (seg_t[:, None, :] == -1) | (seg_t[:, None, :] == seg_t[:, :, None])
        allowed = causal & same & (seg_t[:, None, :] != -2)
        allowed[:, :, 0] |= seg_t == -2  # padding rows look at position 0 only (no empty softmax rows)
        mask = torch.zeros(s_n, 1, length, length, dtype=seq.dtype, device=dev)
        mask.masked_fill_(~allowed[:, None], torch.finfo(seq.dtype).min)
        _, final = self._decode(seq, mask, pos_t)
        states = final[torch.tensor(tgt_rows, device=dev), torch.tensor(tgt_from, device=dev)]
        logits = self.lm_head(states).float()
        if weighting == "token":
            loss = F.cross_entropy(logits, torch.tensor(tgt_ids, device=dev))
        else:
            ce = F.cross_entropy(logits, torch.tensor(tgt_ids, device=dev), reduction="none")
            w = torch.tensor(tgt_w, device=dev)
            loss = (ce * w).sum() / w.sum()
        if not return_states:
            return loss
        return loss, states, torch.tensor(tgt_question, device=dev)

    @torch.no_grad()
    def generate_packed(
        self, images: torch.Tensor, questions: Sequence[Sequence[str]], max_new_tokens: Sequence[Sequence[int]] | int = 8
    ) -> list[list[str]]:
        """`generate` for many questions per image set: the vision prefix runs once per image set and
        its KV cache is shared by that set's questions (same answers as `generate`, much cheaper).

        Each question continues the prefix cache as [pad..][prompt tokens 1..] with positions that
        skip the padding, exactly the positions it has alone.
        """
        s_n = len(questions)
        self.check_images(images, s_n)
        patches = self.embed_images(images)
        dev, nv = patches.device, patches.shape[1]
        prompts = [self._encode([self.prompt.question_prompt(q) for q in qs]) for qs in questions]
        tok0 = {p[0] for ps in prompts for p in ps}
        if len(tok0) != 1:
            raise ValueError("packed questions must share their first prompt token")
        emb = self.language_model.get_input_embeddings()
        prefix = torch.cat([emb(torch.tensor([tok0.pop()], device=dev)).expand(s_n, 1, -1), patches], dim=1)
        p_len = prefix.shape[1]
        res = self.language_model(inputs_embeds=prefix, position_ids=torch.arange(p_len, device=dev).expand(s_n, p_len),
                                  use_cache=True, logits_to_keep=1)
        scene_of = torch.tensor([s for s, ps in enumerate(prompts) for _ in ps], device=dev)
        flat = [p[1:] for ps in prompts for p in ps]
        budgets = ([int(max_new_tokens)] * len(flat) if isinstance(max_new_tokens, int)
                   else [int(b) for bs in max_new_tokens for b in bs])
        n, lq = len(flat), max(len(p) for p in flat)
        ids = torch.full((n, lq), self.pad_id, dtype=torch.long, device=dev)
        qmask = torch.zeros(n, lq, dtype=torch.long, device=dev)
        for i, p in enumerate(flat):
            ids[i, lq - len(p):] = torch.tensor(p, device=dev)
            qmask[i, lq - len(p):] = 1
        cache = res.cache
        cache.reorder_cache(scene_of)  # one copy of its scene's prefix per question
        attn = torch.cat([qmask.new_ones(n, p_len), qmask], dim=1)
        pos = p_len + (qmask.cumsum(-1) - 1).clamp(min=0)
        res = self.language_model(inputs_embeds=emb(ids), attention_mask=attn, position_ids=pos, cache=cache,
                                  use_cache=True, logits_to_keep=1)
        budget = torch.tensor(budgets, device=dev)
        tokens: list[list[int]] = [[] for _ in range(n)]
        active = torch.arange(n, device=dev)  # rows still generating; finished rows leave the batch
        for step in range(max(budgets)):
            nxt = res.logits[:, -1].argmax(-1)
            for r, t in zip(active.tolist(), nxt.tolist()):
                tokens[r].append(t)
            keep = (nxt != self.end_id) & (budget[active] > step + 1)
            if not bool(keep.any()):
                break
            if not bool(keep.all()):
                res.cache.batch_select_indices(keep.nonzero().squeeze(1))
                active, nxt, attn, pos = active[keep], nxt[keep], attn[keep], pos[keep]
            attn = torch.cat([attn, attn.new_ones(len(active), 1)], dim=1)
            pos = pos[:, -1:] + 1
            res = self.language_model(inputs_embeds=emb(nxt)[:, None], attention_mask=attn, position_ids=pos,
                                      cache=res.cache, use_cache=True, logits_to_keep=1)
        texts = [self.decode_answer(r, self.end_id) for r in tokens]
        grouped, k = [], 0
        for ps in prompts:
            grouped.append(texts[k : k + len(ps)])
            k += len(ps)
        return grouped

    @torch.no_grad()
    def generate(self, images, questions, max_new_tokens: int = 8) -> list[str]:
        self.check_images(images, len(questions))
        prompts = self._encode([self.prompt.question_prompt(q) for q in questions])
        a = self._assemble(self.embed_images(images), prompts, None)
        attn, pos = a.attention_mask, a.position_ids
        emb = self.language_model.get_input_embeddings()
        b = len(questions)
        out = torch.full((b, 0), self.pad_id, dtype=torch.long, device=attn.device)
        done = torch.zeros(b, dtype=torch.bool, device=attn.device)
        # KV cache: the prompt once, then one token per step (same numbers as re-running the sequence)
        res = self.language_model(inputs_embeds=a.inputs_embeds, attention_mask=attn, position_ids=pos,
                                  use_cache=True, logits_to_keep=1)
        for step in range(max_new_tokens):
            nxt = res.logits[:, -1].argmax(-1)
            nxt = torch.where(done, torch.full_like(nxt, self.end_id), nxt)
            out = torch.cat([out, nxt[:, None]], dim=1)
            done |= nxt == self.end_id
            if bool(done.all()) or step == max_new_tokens - 1:
                break
            attn = torch.cat([attn, attn.new_ones(b, 1)], dim=1)
            pos = pos[:, -1:] + 1
            res = self.language_model(inputs_embeds=emb(nxt)[:, None], attention_mask=attn, position_ids=pos,
                                      cache=res.cache, use_cache=True, logits_to_keep=1)
        return [self.decode_answer(r, self.end_id) for r in out.tolist()]

    # --- a self-contained folder (config + safetensors + tokenizer) -------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        from .lora import has_lora

        if has_lora(self):
            raise ValueError("this backbone has LoRA adapters; call lora.merge_lora(backbone) before saving it")
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / CONFIG_NAME).write_text(json.dumps(self.config.to_dict(), indent=2))
        write_safetensors(self, path / WEIGHTS_NAME)
        self._tokenizer.save_pretrained(str(path / TOKENIZER_DIR))
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path) -> "PrismaticBackbone":
        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"backbone folder {path} does not exist")
        for need in (CONFIG_NAME, WEIGHTS_NAME, TOKENIZER_DIR):
            if not (path / need).exists():
                raise FileNotFoundError(f"backbone folder {path} lacks {need} (expected config.json, model.safetensors, tokenizer/)")
        cfg = json.loads((path / CONFIG_NAME).read_text())
        if cfg.get("family") != FAMILY:
            raise ValueError(f"{path / CONFIG_NAME} is for family {cfg.get('family')!r}, not {FAMILY!r}")
        model = cls(PrismaticConfig.from_dict(cfg), load_tokenizer(path / TOKENIZER_DIR))
        load_checked_state_dict(model, read_safetensors(path / WEIGHTS_NAME), source=str(path / WEIGHTS_NAME))
        return model.eval()
