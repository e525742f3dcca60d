"""One backbone interface that everything downstream uses.

A backbone turns camera images and instruction text (plus optional appended input
embeddings, the action queries) into the hidden states of every decoder layer in one
decoder pass, and exposes what anchoring and alignment need: masks of the vision, text
and appended positions, the last instruction token, the tokenizer, the frozen LM head and
a way to run the pretrained decoder alone (adapters disabled) on given input embeddings.

Sequence layout contract (all implementations): prompts are LEFT-padded, so for every
sample the appended positions are the last Q positions and all vision and text positions
come before them. Under causal attention the prefix [0, T-Q) never sees the appended
positions, which lets the anchor teacher run on the prefix alone.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator, Sequence

import torch
from torch import nn


@dataclass
class BackboneOutput:
    hidden_states: tuple[torch.Tensor, ...]  # one [B, T, d] per decoder layer (outputs of layers 1..L; the last is pre-norm)
    final_hidden: torch.Tensor  # [B, T, d] output of the final norm (what the LM head reads)
    inputs_embeds: torch.Tensor  # [B, T, d] the decoder's input embeddings
    attention_mask: torch.Tensor  # [B, T] long, 0 on padding
    position_ids: torch.Tensor  # [B, T] long; [3, B, T] for M-RoPE (Qwen2.5-VL): slice with [..., :P]
    vision_mask: torch.Tensor  # [B, T] bool
    text_mask: torch.Tensor  # [B, T] bool
    appended_mask: torch.Tensor  # [B, T] bool
    last_text_index: torch.Tensor  # [B] long, position of the last instruction token

    @property
    def num_appended(self) -> int:
        return int(self.appended_mask[0].sum())

    @property
    def prefix_len(self) -> int:
        """Length of the vision+text prefix (everything before the appended positions)."""
        return self.inputs_embeds.shape[1] - self.num_appended


class VLMBackbone(nn.Module):
    """Abstract base. Subclasses: the Prismatic-style composite and the native Qwen2.5-VL."""

    hidden_size: int
    num_layers: int
    num_cameras: int

    # --- the one forward pass -------------------------------------------------------
    def forward(
        self,
        images: torch.Tensor,  # [B, N_cam, 3, H, W] float in [0, 1]
        instructions: Sequence[str],
        appended_embeds: torch.Tensor | None = None,  # [B, Q, d]
    ) -> BackboneOutput:
        raise NotImplementedError

    # --- what anchoring needs -------------------------------------------------------
    def decoder_hidden_states(
        self,
        inputs_embeds: torch.Tensor,
        attention_mask: torch.Tensor,
        position_ids: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """Run the decoder (no LM head) on given embeddings; one tensor per decoder layer."""
        raise NotImplementedError

    @contextlib.contextmanager
    def adapters_disabled(self) -> Iterator[None]:
        """Within this context the network is the pretrained one (LoRA adapters off).

        Works for any backbone with peft LoRA layers injected in place (lora.apply_lora); a
        backbone without adapters is already the pretrained network.
        """
        from .lora import adapters_disabled

        with adapters_disabled(self):
            yield

    # --- what alignment and the language probe need ----------------------------------
    @property
    def tokenizer(self):  # a transformers PreTrainedTokenizerFast
        return self._tokenizer

    @property
    def lm_head(self) -> nn.Module:
        raise NotImplementedError

    def token_id(self, word: str) -> int:
        """The id of `word` as a single token; raises ValueError if it is not one token."""
        from .tokenizer import single_token_id

        return single_token_id(self.tokenizer, word)

    @torch.no_grad()
    def generate(self, images: torch.Tensor, questions: Sequence[str], max_new_tokens: int = 8) -> list[str]:
        """Greedy answers to questions about the images (VQA / diagnostic language probe)."""
        raise NotImplementedError

    # --- added by the backbone owner (H4); the fields above keep their meaning ------------
    def answer_loss(self, images: torch.Tensor, questions: Sequence[str], answers: Sequence[str]) -> torch.Tensor:
        """Mean next-token cross-entropy of `answers` (+ end-of-turn token) given images and questions.

        This is the pretraining / co-training language loss; questions use the same chat layout as
        `generate`, so what this loss teaches is what `generate` answers.
        """
        raise NotImplementedError

    def check_images(self, images: torch.Tensor, batch: int) -> None:
        """Images must be [B, num_cameras, 3, H, W] for B prompts; the error says what differs."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, N_cam, 3, H, W] float in [0, 1]; got shape {tuple(images.shape)}")
        if images.shape[1] != self.num_cameras:
            names = getattr(self, "camera_names", None)
            which = f" ({', '.join(names)})" if names else ""
            raise ValueError(
                f"got {images.shape[1]} images per sample but this backbone is configured for "
                f"num_cameras={self.num_cameras}{which}; pass exactly that many"
            )
        if images.shape[0] != batch:
            raise ValueError(f"{images.shape[0]} image sets for {batch} prompts")

    def decode_answer(self, ids: Sequence[int], end_id: int) -> str:
        """Generated ids up to the end-of-turn token, as text."""
        ids = list(ids)
        ids = ids[: ids.index(end_id)] if end_id in ids else ids
        return self.tokenizer.decode(ids, skip_special_tokens=True).strip()

    def freeze_lm_head(self) -> None:
        """Freeze the LM head (alignment reads through it frozen); tied input embeddings freeze with it."""
        for p in self.lm_head.parameters():
            p.requires_grad_(False)


def run_decoder(
    decoder: nn.Module,
    layers: Sequence[nn.Module],
    inputs_embeds: torch.Tensor,
    attention_mask: torch.Tensor,
    position_ids: torch.Tensor,
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """Run an HF decoder (no LM head) and return (raw output of every layer, final-norm output).

    Layer outputs are captured with forward hooks because HF's `output_hidden_states` replaces the
    last entry with the final-norm output; the contract wants every layer raw plus `final_hidden`.
    """
    outs: list[torch.Tensor] = []

    def hook(_m, _args, out):
        outs.append(out[0] if isinstance(out, tuple) else out)

    handles = [layer.register_forward_hook(hook) for layer in layers]
    try:
        res = decoder(
            inputs_embeds=inputs_embeds, attention_mask=attention_mask, position_ids=position_ids, use_cache=False
        )
    finally:
        for h in handles:
            h.remove()
    if len(outs) != len(layers):
        raise RuntimeError(f"captured {len(outs)} layer outputs for {len(layers)} decoder layers")
    return tuple(outs), res.last_hidden_state


def append_embeds(
    embeds: torch.Tensor, attention_mask: torch.Tensor, vision_mask: torch.Tensor, appended: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Append `appended` [B, Q, d] after a left-padded prefix (the layout contract above).

    Returns (embeds, attention_mask, vision_mask, appended_mask), all extended by Q positions.
    """
    b, _, d = embeds.shape
    q = 0
    if appended is not None:
        if appended.dim() != 3 or appended.shape[0] != b or appended.shape[2] != d:
            raise ValueError(f"appended_embeds must be [B={b}, Q, d={d}]; got {tuple(appended.shape)}")
        q = appended.shape[1]
        embeds = torch.cat([embeds, appended.to(embeds.dtype)], dim=1)
        attention_mask = torch.cat([attention_mask, attention_mask.new_ones(b, q)], dim=1)
        vision_mask = torch.cat([vision_mask, vision_mask.new_zeros(b, q)], dim=1)
    appended_mask = torch.zeros_like(vision_mask)
    if q:
        appended_mask[:, -q:] = True
    return embeds, attention_mask, vision_mask, appended_mask


def left_pad_positions(attention_mask: torch.Tensor) -> torch.Tensor:
    """Position ids for a LEFT-padded batch: 0 at the first real token, padding clamped to 0."""
    return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)
