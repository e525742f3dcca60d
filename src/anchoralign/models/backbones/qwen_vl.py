"""The native HF VLM, StarVLA's backbone: Qwen2.5-VL (docs/design.md §6.4).

One user message per sample: one image entry per camera (third-person first, then wrist), then the
instruction text; the chat template adds the system prompt and the generation prompt. Each
`<|image_pad|>` placeholder is expanded to the image's merged-patch count (what
`Qwen2_5_VLProcessor` does; done here so that only the tokenizer and the PIL image processor are
needed, neither torchvision nor the video processor). Positions are Qwen2.5-VL's 3-D M-RoPE ids
(`get_rope_index`); appended positions continue after the prompt's largest position, one step each.

`BackboneOutput.position_ids` is therefore `[3, B, T]` for this family (`[B, T]` for Prismatic):
slice it with `[..., :prefix_len]`, which works for both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from transformers import AutoTokenizer, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from ..seeding import own_seed
from .base import BackboneOutput, VLMBackbone, append_embeds, run_decoder
from .prompting import ACTION_QUESTION
from .tokenizer import build_word_tokenizer, tiny_vocabulary_words

IMAGE_PAD = "<|image_pad|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
VIDEO_PAD = "<|video_pad|>"
# The tiny tokenizer's chat template: Qwen2-VL's structure (system turn, image entries, generation prompt).
TINY_CHAT_TEMPLATE = (
    "<|im_start|>system\nyou are a helpful assistant .<|im_end|>\n"
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}{% endif %}"
    "{% endfor %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


class QwenVLBackbone(VLMBackbone):
    def __init__(self, model: Qwen2_5_VLForConditionalGeneration, tokenizer, image_processor, num_cameras: int = 2,
                 instruction_template: str = ACTION_QUESTION):
        super().__init__()
        self.model = model
        self._tokenizer = tokenizer
        self._tokenizer.padding_side = "left"
        self.image_processor = image_processor
        self.num_cameras = num_cameras
        self.instruction_template = instruction_template
        tcfg = model.config.text_config
        self.hidden_size = tcfg.hidden_size
        self.num_layers = tcfg.num_hidden_layers
        self.image_token_id = model.config.image_token_id
        self.merge = model.config.vision_config.spatial_merge_size
        self.end_id = tokenizer.convert_tokens_to_ids("<|im_end|>")
        self.pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else self.end_id

    # --- construction ----------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, name_or_path: str | Path, num_cameras: int = 2, dtype: torch.dtype | None = None,
                        attn_implementation: str = "sdpa", image_pixels: int = 224 * 224) -> "QwenVLBackbone":
        """A local folder or hub id (the hub only where the machine can reach it)."""
        p = Path(name_or_path)
        if (p.is_absolute() or str(name_or_path).startswith(".")) and not p.is_dir():
            raise FileNotFoundError(f"Qwen2.5-VL folder {p} does not exist")
        try:
            model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
                str(name_or_path), dtype=dtype or "auto", attn_implementation=attn_implementation
            )
            tok = AutoTokenizer.from_pretrained(str(name_or_path))
            ip = Qwen2VLImageProcessorPil.from_pretrained(str(name_or_path))
        except OSError as e:
            raise FileNotFoundError(f"cannot load Qwen2.5-VL from {name_or_path!r}: {e}") from e
        # fixed image size: 224x224 -> 64 merged tokens per image (StarVLA's LIBERO setting)
        ip.min_pixels = ip.max_pixels = image_pixels
        if hasattr(ip, "size") and isinstance(ip.size, dict):
            ip.size = {"shortest_edge": image_pixels, "longest_edge": image_pixels}
        return cls(model, tok, ip, num_cameras=num_cameras)

    @classmethod
    def tiny(cls, seed: int = 0, num_cameras: int = 2, image_size: int = 64) -> "QwenVLBackbone":
        """Randomly initialised tiny Qwen2.5-VL (tests): 2+2 layers, 64x64 images -> 4 tokens each."""
        tok = build_word_tokenizer(tiny_vocabulary_words())
        tok.add_special_tokens({"additional_special_tokens": ["<|im_start|>", "<|im_end|>", VISION_START, VISION_END,
                                                              IMAGE_PAD, VIDEO_PAD]})
        tok.chat_template = TINY_CHAT_TEMPLATE
        side = (image_size // 28) * 28 or 28
        ip = Qwen2VLImageProcessorPil(patch_size=14, merge_size=2, temporal_patch_size=2,
                                      size={"shortest_edge": side * side, "longest_edge": side * side})
        ids = {t: tok.convert_tokens_to_ids(t) for t in (IMAGE_PAD, VIDEO_PAD, VISION_START, VISION_END)}
        cfg = Qwen2_5_VLConfig(
            text_config=dict(vocab_size=len(tok), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                             num_attention_heads=4, num_key_value_heads=2, tie_word_embeddings=True,
                             rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3]}),
            vision_config=dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                               patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=56,
                               fullatt_block_indexes=[1]),
            image_token_id=ids[IMAGE_PAD], video_token_id=ids[VIDEO_PAD], vision_start_token_id=ids[VISION_START],
            vision_end_token_id=ids[VISION_END], tie_word_embeddings=True, bos_token_id=None,
            eos_token_id=tok.convert_tokens_to_ids("<|im_end|>"), pad_token_id=tok.pad_token_id,
        )
        with own_seed(seed):  # the run's generator goes on untouched
            return cls(Qwen2_5_VLForConditionalGeneration(cfg), tok, ip, num_cameras=num_cameras)

    # --- interface bits -----------------------------------------------------------------
    @property
    def lm_head(self) -> nn.Module:
        return self.model.lm_head

    @property
    def decoder(self) -> nn.Module:
        return self.model.model.language_model

    # --- inputs ---------------------------------------------------------------------------
    def _prepare(self, images: torch.Tensor, texts: Sequence[str], suffixes: Sequence[str] | None = None):
        """Tokenise the chat prompts with expanded image placeholders and embed them (images scattered in)."""
        b = len(texts)
        self.check_images(images, b)
        arrays = [np.ascontiguousarray((img.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy())
                  for img in images.flatten(0, 1)]
        vis = self.image_processor(images=arrays, return_tensors="pt")
        grid = vis["image_grid_thw"]
        counts = (grid.prod(-1) // self.merge**2).tolist()
        rows = []
        for i, text in enumerate(texts):
            msg = [{"role": "user", "content": [{"type": "image"}] * self.num_cameras + [{"type": "text", "text": text}]}]
            prompt = self._tokenizer.apply_chat_template(msg, add_generation_prompt=True, tokenize=False)
            ids = self._tokenizer(prompt, add_special_tokens=False)["input_ids"]
            out, k = [], i * self.num_cameras
            for t in ids:
                if t == self.image_token_id:
                    out.extend([t] * counts[k])
                    k += 1
                else:
                    out.append(t)
            if k != (i + 1) * self.num_cameras:
                raise ValueError(f"the chat template produced {k - i * self.num_cameras} image placeholders for "
                                 f"{self.num_cameras} cameras")
            if suffixes is not None:
                out = out + self._tokenizer(suffixes[i], add_special_tokens=False)["input_ids"]
            rows.append(out)
        length = max(len(r) for r in rows)
        dev = self.model.device
        input_ids = torch.full((b, length), self.pad_id, dtype=torch.long)
        attn = torch.zeros(b, length, dtype=torch.long)
        for i, r in enumerate(rows):
            input_ids[i, length - len(r):] = torch.tensor(r)
            attn[i, length - len(r):] = 1
        input_ids, attn = input_ids.to(dev), attn.to(dev)
        image_mask = input_ids == self.image_token_id
        embeds = self.model.get_input_embeddings()(input_ids)
        feats = self.model.model.get_image_features(vis["pixel_values"].to(dev), grid.to(dev), return_dict=True)
        feats = torch.cat(feats.pooler_output, dim=0).to(embeds.dtype)
        embeds = embeds.masked_scatter(image_mask[..., None].expand_as(embeds), feats)
        pos, _ = self.model.model.get_rope_index(input_ids, image_mask.int(), image_grid_thw=grid.to(dev),
                                                 attention_mask=attn)
        return input_ids, embeds, attn, pos, image_mask, rows

    @staticmethod
    def _extend_positions(pos: torch.Tensor, n: int) -> torch.Tensor:
        """Append n text positions (equal on all 3 axes) after each sample's largest position."""
        start = pos.amax(dim=(0, 2)) + 1  # [B]
        ext = start[None, :, None] + torch.arange(n, device=pos.device)[None, None]
        return torch.cat([pos, ext.expand(3, -1, -1)], dim=2)

    def _decode(self, embeds, attn, pos):
        return run_decoder(self.decoder, self.decoder.layers, embeds, attn, pos)

    # --- the one forward pass ---------------------------------------------------------------
    def forward(self, images, instructions, appended_embeds=None) -> BackboneOutput:
        texts = [self.instruction_template.format(instruction=s.strip().lower().rstrip(".")) for s in instructions]
        _, embeds, attn, pos, image_mask, _ = self._prepare(images, texts)
        b, t = embeds.shape[:2]  # the prefix: its last position is the last instruction token
        embeds, attn, image_mask, appended = append_embeds(embeds, attn, image_mask, appended_embeds)
        if appended_embeds is not None:
            pos = self._extend_positions(pos, appended_embeds.shape[1])
        layers, final = self._decode(embeds, attn, pos)
        return BackboneOutput(
            hidden_states=layers, final_hidden=final, inputs_embeds=embeds, attention_mask=attn, position_ids=pos,
            vision_mask=image_mask, text_mask=attn.bool() & ~image_mask & ~appended, appended_mask=appended,
            last_text_index=torch.full((b,), t - 1, dtype=torch.long, device=embeds.device),
        )

    def decoder_hidden_states(self, inputs_embeds, attention_mask, position_ids):
        if position_ids.dim() == 2:  # plain text positions: the same on the three M-RoPE axes
            position_ids = position_ids[None].expand(3, -1, -1)
        return self._decode(inputs_embeds, attention_mask, position_ids)[0]

    # --- language -------------------------------------------------------------------------
    def answer_loss(self, images, questions, answers) -> torch.Tensor:
        if len(questions) != len(answers):
            raise ValueError(f"{len(questions)} questions but {len(answers)} answers")
        suffixes = [f"{a.strip()}<|im_end|>" for a in answers]
        ids, embeds, attn, pos, _, rows = self._prepare(images, list(questions), suffixes)
        _, final = self._decode(embeds, attn, pos)
        n_ans = [len(self._tokenizer(s, add_special_tokens=False)["input_ids"]) for s in suffixes]
        t = ids.shape[1]
        b_idx = torch.cat([torch.full((n,), i) for i, n in enumerate(n_ans)]).to(ids.device)
        cols = torch.cat([torch.arange(t - n, t) for n in n_ans]).to(ids.device)
        logits = self.lm_head(final[b_idx, cols - 1]).float()
        return F.cross_entropy(logits, ids[b_idx, cols])

    @torch.no_grad()
    def generate(self, images, questions, max_new_tokens: int = 8) -> list[str]:
        _, embeds, attn, pos, _, _ = self._prepare(images, list(questions))
        emb = self.model.get_input_embeddings()
        b = len(questions)
        out = []
        done = torch.zeros(b, dtype=torch.bool, device=embeds.device)
        for _ in range(max_new_tokens):
            _, final = self._decode(embeds, attn, pos)
            nxt = self.lm_head(final[:, -1]).argmax(-1)
            nxt = torch.where(done, torch.full_like(nxt, self.end_id), nxt)
            out.append(nxt)
            done |= nxt == self.end_id
            if bool(done.all()):
                break
            embeds = torch.cat([embeds, emb(nxt)[:, None]], dim=1)
            attn = torch.cat([attn, attn.new_ones(b, 1)], dim=1)
            pos = self._extend_positions(pos, 1)
        return [self.decode_answer(r, self.end_id) for r in torch.stack(out, dim=1).tolist()]
