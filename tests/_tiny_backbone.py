"""A test-only backbone implementing `VLMBackbone` with a real tiny `Qwen2ForCausalLM`.

It lets the objective and policy tests run without the shipped tiny VLM: a conv patchifier
for vision, H4's word tokenizer, left padding, appended embeddings last, peft LoRA optional.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn
from transformers import Qwen2Config, Qwen2ForCausalLM

from anchoralign.models.backbones.base import BackboneOutput, VLMBackbone
from anchoralign.models.backbones.tokenizer import build_word_tokenizer, single_token_id

WORDS = ("forward backward left right up down purple seven today music tree math pick the red green blue "
         "mug cube bowl plate place it on and what action should robot take to ?").split()


class TinyTestBackbone(VLMBackbone):
    def __init__(self, hidden_size: int = 32, num_layers: int = 2, num_cameras: int = 2, patch: int = 16,
                 lora_rank: int = 0, seed: int = 0):
        super().__init__()
        g = torch.random.fork_rng()
        with g:
            torch.manual_seed(seed)
            self._tok = build_word_tokenizer(WORDS)
            cfg = Qwen2Config(vocab_size=len(self._tok), hidden_size=hidden_size, intermediate_size=2 * hidden_size,
                              num_hidden_layers=num_layers, num_attention_heads=4, num_key_value_heads=2,
                              tie_word_embeddings=True, max_position_embeddings=256)
            self.lm = Qwen2ForCausalLM(cfg)
            self.patchify = nn.Conv2d(3, hidden_size, kernel_size=patch, stride=patch)
        self.hidden_size, self.num_layers, self.num_cameras = hidden_size, num_layers, num_cameras
        self.lora_rank = lora_rank
        if lora_rank:
            from peft import LoraConfig, get_peft_model

            self.lm = get_peft_model(self.lm, LoraConfig(r=lora_rank, lora_alpha=2 * lora_rank, target_modules="all-linear",
                                                         init_lora_weights="gaussian"))
            # peft's gaussian init keeps B = 0, so the LoRA network equals the base one at init.

    def _core(self):
        return self.lm.get_base_model() if self.lora_rank else self.lm

    @property
    def tokenizer(self):
        return self._tok

    @property
    def lm_head(self) -> nn.Module:
        return self._core().lm_head

    def token_id(self, word: str) -> int:
        return single_token_id(self._tok, word)

    @contextlib.contextmanager
    def adapters_disabled(self):
        if not self.lora_rank:
            yield
            return
        with self.lm.disable_adapter():
            yield

    def decoder_hidden_states(self, inputs_embeds, attention_mask, position_ids):
        out = self._core().model(inputs_embeds=inputs_embeds, attention_mask=attention_mask, position_ids=position_ids,
                                 output_hidden_states=True)
        return tuple(out.hidden_states[1:])

    def forward(self, images, instructions, appended_embeds=None) -> BackboneOutput:
        B, N = images.shape[:2]
        v = self.patchify(images.flatten(0, 1)).flatten(2).transpose(1, 2)  # [B*N, p, d]
        v = v.reshape(B, -1, self.hidden_size)
        enc = self._tok(list(instructions), add_special_tokens=False, padding=True, return_tensors="pt")
        ids, am = enc["input_ids"], enc["attention_mask"]
        t = self._core().model.embed_tokens(ids)
        Q = 0 if appended_embeds is None else appended_embeds.shape[1]
        Nv, Nt = v.shape[1], t.shape[1]
        # Left padding: text pads are moved in front of the vision block.
        n_pad = (am == 0).sum(1)
        rows = []
        for b in range(B):
            p = int(n_pad[b])
            parts = [t[b, :p], v[b], t[b, p:]] + ([appended_embeds[b]] if Q else [])
            rows.append(torch.cat(parts, 0))
        emb = torch.stack(rows)
        T = emb.shape[1]
        pos = torch.arange(T).unsqueeze(0).expand(B, -1)
        attn = (pos >= n_pad[:, None]).long()
        position_ids = (pos - n_pad[:, None]).clamp_min(0)
        vision = (pos >= n_pad[:, None]) & (pos < n_pad[:, None] + Nv)
        appended = pos >= T - Q
        text = (pos >= n_pad[:, None] + Nv) & ~appended
        out = self._core().model(inputs_embeds=emb, attention_mask=attn, position_ids=position_ids, output_hidden_states=True)
        hs = tuple(out.hidden_states[1:])
        return BackboneOutput(hidden_states=hs, final_hidden=out.last_hidden_state, inputs_embeds=emb,
                              attention_mask=attn, position_ids=position_ids, vision_mask=vision, text_mask=text,
                              appended_mask=appended, last_text_index=torch.full((B,), T - Q - 1, dtype=torch.long))
