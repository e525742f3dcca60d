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
    position_ids: torch.Tensor  # [B, T] long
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
        """Within this context the network is the pretrained one (LoRA adapters off)."""
        yield

    # --- what alignment and the language probe need ----------------------------------
    @property
    def tokenizer(self):  # a transformers PreTrainedTokenizerFast
        raise NotImplementedError

    @property
    def lm_head(self) -> nn.Module:
        raise NotImplementedError

    def token_id(self, word: str) -> int:
        """The id of `word` as a single token; raises ValueError if it is not one token."""
        raise NotImplementedError

    @torch.no_grad()
    def generate(self, images: torch.Tensor, questions: Sequence[str], max_new_tokens: int = 8) -> list[str]:
        """Greedy answers to questions about the images (VQA / diagnostic language probe)."""
        raise NotImplementedError
