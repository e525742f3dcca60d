"""Analytic FLOPs of one training step of the Prismatic-style VLA policy, and the anchor's floor.

FLOP model (what is counted; everything else is left out):
- A linear layer costs 2·in·out per token it reads (a multiply and an add); biases, norms,
  activations, RoPE, softmax, losses and the optimizer step are element-wise and not counted.
- Attention costs 4·H·n_q·n_k·head_dim per sample (QKᵀ and AV). Decoder attention is counted
  over the full T×T square of the sequence (what SDPA with a padding mask computes), the
  teacher's over P×P of its prefix.
- The patch embedding convolution counts as a linear layer 3·p²→width per patch.
- Backward, per linear layer: the weight gradient (2·in·out per token) when its weight trains,
  plus the input gradient (2·in·out per token) when its input needs a gradient. So a layer
  that trains fully inside the graph costs 2× its forward, a frozen base weight under LoRA 1×
  (input gradient only). A LoRA pair A (r×in), B (out×r) adds 2·r·(in+out) forward and, in
  backward, dB + dh + dA = 2·r·(2·out + in), plus dx through A (2·r·in) when the input needs it.
  Attention backward is 2× its forward where its inputs need gradients, 0 where none do.
- Which inputs need gradients follows the autograd graph of the policy: pixels and the
  frozen patch embedding do not (so the first block's q/k/v of each tower compute no input
  gradient under LoRA), a tower block whose output is not read (Prismatic's
  `vision_feature_layer=-2` leaves the last one) gets no backward, the decoder's inputs do
  (projected patches and the trainable action queries), the LM head is frozen (the align head
  reads it detached, so only its input gradient flows, and only when L_align trains).
- The anchor teacher (`anchor_input=student_embeds`) is one decoder forward over the P
  vision+text positions, base weights only (adapters disabled), no backward; with
  `anchor_input=teacher_towers` the pretrained towers and projector run forward too.

floor_ratio = 1 + FLOPs(teacher decoder forward over the prefix) / FLOPs(BC training step).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class Tower:
    """One ViT tower (DINOv2 or SigLIP): tokens per image = patches + prefix (CLS, registers)."""

    width: int
    layers: int
    mlp: int  # MLP hidden width
    heads: int
    patch: int
    prefix: int = 0
    used_layers: int | None = None  # blocks whose output is read (None = all)


@dataclass(frozen=True)
class Decoder:
    hidden: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    intermediate: int
    vocab: int


@dataclass(frozen=True)
class BridgeHead:
    dim: int
    heads: int
    blocks: int


@dataclass(frozen=True)
class StepShape:
    """Everything the FLOP count needs: the model's sizes and the batch's sequence lengths."""

    batch: int
    cameras: int
    image_size: int
    towers: tuple[Tower, ...]
    decoder: Decoder
    text_tokens: int  # per sample, incl. left padding
    queries: int  # appended action queries Q
    chunk: int  # K
    head: BridgeHead
    finetune: str = "lora"  # lora | full | frozen
    lora_rank: int = 0
    proprio_dim: int = 8
    action_dim: int = 7
    raw_features: str = "vision"  # the head reads the vision positions
    merge: int = 1  # projector_merge: k x k patches per LM vision token
    locator_width: int = 0  # the policy's target locator (models/grounding.py); 0: none
    locator_cameras: int = 0  # the cameras whose vision tokens it points at in a training step; 0: it is not
    # run per step (read_at: first: the step reads its episode's answer from a table)
    locator_layers: int = 1  # decoder layers whose states it reads side by side (policy.locator.token_layer)
    locator_features: int = 5  # what its projector reads of the answer (+4 with policy.locator.relative)

    @property
    def patches(self) -> int:
        p = {t.patch for t in self.towers}
        if len(p) != 1:
            raise ValueError(f"towers have different patch sizes {sorted(p)}")
        return (self.image_size // p.pop()) ** 2

    @property
    def vision_tokens(self) -> int:
        return self.cameras * self.patches // self.merge**2

    @property
    def prefix(self) -> int:
        """P: the vision + text positions (all that the teacher runs)."""
        return self.vision_tokens + self.text_tokens

    @property
    def seq(self) -> int:
        return self.prefix + self.queries

    @property
    def vision_dim(self) -> int:
        return sum(t.width for t in self.towers)


@dataclass
class Flops:
    fwd: float = 0.0
    bwd: float = 0.0
    parts: dict[str, list[float]] = field(default_factory=dict)  # name -> [fwd, bwd]

    @property
    def total(self) -> float:
        return self.fwd + self.bwd

    def add(self, part: str, fwd: float, bwd: float = 0.0) -> None:
        self.fwd += fwd
        self.bwd += bwd
        acc = self.parts.setdefault(part, [0.0, 0.0])
        acc[0] += fwd
        acc[1] += bwd


def linear(n: float, fin: int, fout: int, mode: str, in_grad: bool, out_grad: bool = True, r: int = 0) -> tuple[float, float]:
    """(forward, backward) FLOPs of a linear layer reading n tokens.

    mode: full (weight trains), frozen (weight fixed), lora (frozen base + rank-r adapters that train).
    in_grad: the input needs a gradient; out_grad: any gradient reaches the output at all.
    """
    base = 2.0 * n * fin * fout
    fwd = base + (2.0 * n * r * (fin + fout) if mode == "lora" else 0.0)
    if not out_grad:
        return fwd, 0.0
    bwd = base if in_grad else 0.0  # dx through the base weight
    if mode == "full":
        bwd += base  # dW
    elif mode == "lora":
        bwd += 2.0 * n * r * (2 * fout + fin) + (2.0 * n * r * fin if in_grad else 0.0)
    elif mode != "frozen":
        raise ValueError(f"linear mode must be full, frozen or lora, got {mode!r}")
    return fwd, bwd


def attention(batch: float, heads: int, nq: int, nk: int, head_dim: int, grad: bool) -> tuple[float, float]:
    fwd = 4.0 * batch * heads * nq * nk * head_dim
    return fwd, (2.0 * fwd if grad else 0.0)


def _backbone_mode(s: StepShape) -> str:
    return {"lora": "lora", "full": "full", "frozen": "frozen"}[s.finetune]


def _tower(f: Flops, s: StepShape, t: Tower, name: str) -> None:
    mode, r = _backbone_mode(s), s.lora_rank
    grad = s.finetune != "frozen"
    m = s.batch * s.cameras  # images
    n = m * (s.patches + t.prefix)
    conv_mode = "full" if s.finetune == "full" else "frozen"  # a conv gets no LoRA (nn.Linear only)
    f.add(name, *linear(m * s.patches, 3 * t.patch * t.patch, t.width, conv_mode, in_grad=False, out_grad=grad))
    used = t.layers if t.used_layers is None else t.used_layers
    for i in range(t.layers):
        g = grad and i < used
        first = i == 0
        for _ in range(3):  # q, k, v read LN(embeddings): no input gradient in block 0 unless the conv trains
            f.add(name, *linear(n, t.width, t.width, mode, in_grad=not first or s.finetune == "full", out_grad=g, r=r))
        f.add(name + ".attn", *attention(m, t.heads, s.patches + t.prefix, s.patches + t.prefix, t.width // t.heads, g))
        f.add(name, *linear(n, t.width, t.width, mode, in_grad=True, out_grad=g, r=r))
        f.add(name, *linear(n, t.width, t.mlp, mode, in_grad=True, out_grad=g, r=r))
        f.add(name, *linear(n, t.mlp, t.width, mode, in_grad=True, out_grad=g, r=r))


def _projector(f: Flops, s: StepShape, mode: str, grad: bool, r: int, part: str) -> None:
    """Prismatic's fused-GELU MLP over every vision token: D -> 4D -> d -> d (D = k^2 fused widths)."""
    n_img = s.batch * s.vision_tokens
    dv = s.vision_dim * s.merge**2
    for fin, fout in ((dv, 4 * dv), (4 * dv, s.decoder.hidden), (s.decoder.hidden, s.decoder.hidden)):
        f.add(part, *linear(n_img, fin, fout, mode, True, grad, r))


def _decoder_layers(f: Flops, s: StepShape, n_tok: int, mode: str, in_grad: bool, out_grad: bool, r: int, part: str) -> None:
    d = s.decoder
    n = s.batch * n_tok
    for _ in range(d.layers):
        f.add(part, *linear(n, d.hidden, d.heads * d.head_dim, mode, in_grad, out_grad, r))
        f.add(part, *linear(n, d.hidden, d.kv_heads * d.head_dim, mode, in_grad, out_grad, r))
        f.add(part, *linear(n, d.hidden, d.kv_heads * d.head_dim, mode, in_grad, out_grad, r))
        f.add(part + ".attn", *attention(s.batch, d.heads, n_tok, n_tok, d.head_dim, out_grad))
        f.add(part, *linear(n, d.heads * d.head_dim, d.hidden, mode, in_grad, out_grad, r))
        f.add(part, *linear(n, d.hidden, d.intermediate, mode, in_grad, out_grad, r))
        f.add(part, *linear(n, d.hidden, d.intermediate, mode, in_grad, out_grad, r))
        f.add(part, *linear(n, d.intermediate, d.hidden, mode, in_grad, out_grad, r))


def step_flops(s: StepShape, align_trains: bool = False) -> Flops:
    """One training step of the policy (L_action, plus L_align's backward when it trains)."""
    if s.raw_features != "vision":
        raise ValueError("the FLOP model covers raw_features=vision (the head reads the vision positions)")
    f = Flops()
    mode, r, grad = _backbone_mode(s), s.lora_rank, s.finetune != "frozen"
    for i, t in enumerate(s.towers):
        _tower(f, s, t, f"vision{i}")
    d, B = s.decoder, s.batch
    _projector(f, s, mode, grad, r, "projector")
    # The decoder's inputs always need a gradient when it trains (the action queries train).
    _decoder_layers(f, s, s.seq, mode, in_grad=grad, out_grad=grad, r=r, part="decoder")
    # Proprio projector (trains; its input is data).
    f.add("proprio", *linear(B, s.proprio_dim, d.hidden, "full", in_grad=False))
    f.add("proprio", *linear(B, d.hidden, d.hidden, "full", in_grad=True))
    # Bridge Attention head: one block per decoder layer, all weights train.
    h, K, Q, Nr = s.head, s.chunk, s.queries, s.vision_tokens
    f.add("head", *linear(K, h.dim, h.dim, "full", in_grad=True))  # fc1 on the shared latents (once per step)
    for _ in range(h.blocks):
        for _ in range(3):  # q_proj, k_self, v_self
            f.add("head", *linear(B * K, h.dim, h.dim, "full", in_grad=True))
        for _ in range(2):  # k_adapter, v_adapter: action-query states + proprio
            f.add("head", *linear(B * (Q + 1), d.hidden, h.dim, "full", in_grad=True))
        for _ in range(2):  # k_task, v_task: raw vision states
            f.add("head", *linear(B * Nr, d.hidden, h.dim, "full", in_grad=grad))
        f.add("head.attn", *attention(B, h.heads, K, K + Q + 1 + Nr, h.dim // h.heads, True))
        f.add("head", *linear(B * K, h.dim, h.dim, "full", in_grad=True))  # o_proj
        f.add("head", *linear(B * K, h.dim, h.dim, "full", in_grad=True))  # ffn
    f.add("head", *linear(B * K, h.dim, s.action_dim, "full", in_grad=True))  # fc2
    if s.locator_width and s.locator_cameras:
        # The target locator: frozen in finetuning and reading stop-gradient states (forward only).
        w, Nr, dv = s.locator_width, Nr * s.locator_cameras // s.cameras, d.hidden * s.locator_layers
        f.add("locator", *linear(B * Nr, dv, w, "frozen", in_grad=False, out_grad=False))  # key
        f.add("locator", *linear(B, d.hidden, w, "frozen", in_grad=False, out_grad=False))  # code
        f.add("locator", *linear(B, w, w, "frozen", in_grad=False, out_grad=False))
        f.add("locator", 2.0 * B * Nr * w)  # token scores: key . code
        f.add("locator", *linear(B * Nr, dv, 1, "frozen", in_grad=False, out_grad=False))  # plate score
        f.add("locator", *linear(B * Nr, dv, w, "frozen", in_grad=False, out_grad=False))  # position
        f.add("locator", *linear(B * Nr, w, 2, "frozen", in_grad=False, out_grad=False))
        f.add("locator", 2 * 2.0 * B * Nr * 2)  # the two score-weighted means of the positions
        f.add("locator", *linear(B, d.hidden, w, "frozen", in_grad=False, out_grad=False))  # height
        f.add("locator", *linear(B, w, 1, "frozen", in_grad=False, out_grad=False))
    if s.locator_width:  # its projector into the proprio token, whose weight trains on a detached input
        f.add("locator", *linear(B, s.locator_features, d.hidden, "full", in_grad=False))
    # Align head: W_proj then the frozen LM head on h_pre; logits are computed in every arm,
    # the backward only runs when L_align trains.
    f.add("align", *linear(B, d.hidden, d.hidden, "full", in_grad=grad, out_grad=align_trains))
    f.add("align", *linear(B, d.hidden, d.vocab, "frozen", in_grad=True, out_grad=align_trains))
    return f


def anchor_flops(s: StepShape, teacher_towers: bool = False) -> Flops:
    """The teacher pass: the pretrained decoder (base weights) over the P prefix positions, no backward;
    with `teacher_towers` (anchor_input=teacher_towers) also the pretrained towers and projector."""
    f = Flops()
    if teacher_towers:
        fz = replace(s, finetune="frozen")  # base weights, no gradient anywhere
        for t in s.towers:
            _tower(f, fz, t, "anchor.vision")
        _projector(f, fz, "frozen", False, 0, "anchor.projector")
    _decoder_layers(f, s, s.prefix, "frozen", in_grad=False, out_grad=False, r=0, part="anchor")
    return f


def floor_ratio(s: StepShape, teacher_towers: bool = False) -> float:
    return 1.0 + anchor_flops(s, teacher_towers).total / step_flops(s).total


# --- from a built policy -------------------------------------------------------------------------

def towers_of(pc) -> tuple[Tower, ...]:
    """The two towers of a `PrismaticConfig` (DINOv2 with CLS + registers, SigLIP without prefix)."""
    out = []
    fl = pc.vision_feature_layer
    for hf, prefix in ((pc.dino_config(), 1 + getattr(pc.dino_config(), "num_register_tokens", 0)), (pc.siglip_config(), 0)):
        if getattr(hf, "use_swiglu_ffn", False):
            raise ValueError("the FLOP model covers DINOv2's plain MLP, not its SwiGLU variant")
        mlp = int(hf.hidden_size * hf.mlp_ratio) if hasattr(hf, "mlp_ratio") else int(hf.intermediate_size)
        used = hf.num_hidden_layers + 1 + fl if fl < 0 else fl  # hidden_states[fl] is the output of this many blocks
        out.append(Tower(width=hf.hidden_size, layers=hf.num_hidden_layers, mlp=mlp, heads=hf.num_attention_heads,
                         patch=hf.patch_size, prefix=prefix, used_layers=used))
    return tuple(out)


def decoder_of(pc) -> Decoder:
    lc = pc.llm_config()
    hd = getattr(lc, "head_dim", None) or lc.hidden_size // lc.num_attention_heads
    return Decoder(hidden=lc.hidden_size, layers=lc.num_hidden_layers, heads=lc.num_attention_heads,
                   kv_heads=lc.num_key_value_heads, head_dim=hd, intermediate=lc.intermediate_size, vocab=lc.vocab_size)


def shape_of(policy, batch: int, text_tokens: int) -> StepShape:
    """The StepShape of a `VLAPolicy` on a Prismatic backbone (sizes read from its configs)."""
    from anchoralign.models.backbones.prismatic import PrismaticBackbone
    from anchoralign.models.heads.bridge_attention import BridgeAttentionHead

    bb = policy.backbone
    if not isinstance(bb, PrismaticBackbone):
        raise ValueError(f"the FLOP model covers the Prismatic backbone; got {type(bb).__name__}")
    head = policy.action_head
    if not isinstance(head, BridgeAttentionHead):
        raise ValueError(f"the FLOP model covers the bridge_attention head (action_head=bridge_attention); "
                         f"got {type(head).__name__}")
    pc = bb.config
    blk = head.blocks[0]
    lora = getattr(bb, "lora_settings", None)
    r = int(lora.r) if policy.finetune == "lora" and lora is not None and lora.enabled else 0
    return StepShape(
        batch=batch, cameras=bb.num_cameras, image_size=pc.image_size, towers=towers_of(pc), decoder=decoder_of(pc),
        text_tokens=text_tokens, queries=policy.num_action_queries, chunk=head.chunk_size,
        head=BridgeHead(dim=blk.h * blk.hd, heads=blk.h, blocks=len(head.blocks)),
        finetune=policy.finetune, lora_rank=r, proprio_dim=policy.proprio_projector[0].in_features,
        action_dim=head.action_dim, raw_features=policy.raw_features, merge=int(getattr(pc, "projector_merge", 1)),
        locator_width=0 if policy.locator is None else int(policy.locator.cfg.width),
        locator_cameras=0 if policy.locator is None or policy.reads_locator_once else
        (bb.num_cameras if policy.locator.cfg.camera is None else 1),
        locator_layers=1 if policy.locator is None else len(policy.locator.cfg.layers),
        locator_features=5 if policy.locator is None else int(policy.locator_projector.in_features),
    )


def with_batch(s: StepShape, batch: int) -> StepShape:
    return replace(s, batch=batch)
