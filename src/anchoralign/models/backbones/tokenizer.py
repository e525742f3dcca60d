"""The tiny VLM's word-level tokenizer, built with `tokenizers` and saved in HF format.

Every word the embedded world emits is one token, so each direction word and each Scatter word
is a single vocabulary entry the frozen LM head can score. Pre-tokenisation splits text exactly
like `anchoralign.sim.tabletop.vocabulary.tokenize_words` (lower-case, letters / digits / single
punctuation marks), so "the world's words tokenise into the vocabulary" is one shared rule.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable

from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS, SCATTER_WORDS

PAD_TOKEN = "<|endoftext|>"  # pad = eos, as in Qwen2
UNK_TOKEN = "<unk>"
IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
# Spare special tokens (like Qwen's "extra" tokens) so downstream code can claim ids without
# changing the vocabulary size or the shipped weights.
NUM_EXTRA_TOKENS = 16
SPECIAL_TOKENS: tuple[str, ...] = (PAD_TOKEN, UNK_TOKEN, IM_START, IM_END) + tuple(
    f"<|extra_{i}|>" for i in range(NUM_EXTRA_TOKENS)
)

# Words of the prompt templates (prompting.py) and of the diagnostic motion question.
PROMPT_WORDS: tuple[str, ...] = tuple(
    "system user assistant you are a helpful what action should the robot take to ? . , "
    "which direction will move next in is it gripper open closed yes no and of on".split()
)

# Same rule as vocabulary.tokenize_words: runs of letters, runs of digits, any other single char.
_SPLIT_PATTERN = r"[a-z]+|[0-9]+|[^\sa-z0-9]"


def tiny_vocabulary_words() -> list[str]:
    """The world's words plus direction, Scatter and prompt words (sorted, unique)."""
    from anchoralign.sim.tabletop import world_words

    return sorted(set(world_words()) | set(DIRECTION_WORDS) | set(SCATTER_WORDS) | set(PROMPT_WORDS))


def build_word_tokenizer(words: Iterable[str]) -> PreTrainedTokenizerFast:
    """A word-level `PreTrainedTokenizerFast`: special tokens first (ids 0..), then `words`."""
    words = [w for w in dict.fromkeys(words) if w not in SPECIAL_TOKENS]
    bad = [w for w in words if w != w.lower() or len(re.findall(_SPLIT_PATTERN, w)) != 1]
    if bad:
        raise ValueError(f"words must be lower-case single tokens under the split rule {_SPLIT_PATTERN!r}; got {bad[:10]}")
    vocab = {tok: i for i, tok in enumerate(SPECIAL_TOKENS)}
    for w in words:
        vocab[w] = len(vocab)
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token=UNK_TOKEN))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Split(Regex(_SPLIT_PATTERN), behavior="isolated")]
    )
    tok.decoder = decoders.WordPiece(prefix="##", cleanup=True)  # joins words with spaces, tidies " ?"
    tok.add_special_tokens(list(SPECIAL_TOKENS))
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=PAD_TOKEN,
        eos_token=PAD_TOKEN,
        unk_token=UNK_TOKEN,
        additional_special_tokens=[IM_START, IM_END],
        padding_side="left",
        model_max_length=4096,
    )
    return fast


def build_tiny_tokenizer() -> PreTrainedTokenizerFast:
    return build_word_tokenizer(tiny_vocabulary_words())


def save_tokenizer(tokenizer: PreTrainedTokenizerFast, path: str | Path) -> Path:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tokenizer.save_pretrained(str(path))
    return path


def load_tokenizer(path: str | Path) -> PreTrainedTokenizerFast:
    path = Path(path)
    if not (path / "tokenizer.json").exists() and not (path / "tokenizer_config.json").exists():
        raise FileNotFoundError(f"no HF tokenizer at {path} (expected tokenizer.json / tokenizer_config.json)")
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(path))
    tok.padding_side = "left"  # the backbone contract: LEFT padding
    return tok


def single_token_id(tokenizer, word: str) -> int:
    """Id of `word` as exactly one known token; ValueError naming the word otherwise."""
    ids = tokenizer(word, add_special_tokens=False)["input_ids"]
    if len(ids) != 1 or (tokenizer.unk_token_id is not None and ids[0] == tokenizer.unk_token_id):
        pieces = tokenizer.convert_ids_to_tokens(ids)
        raise ValueError(f"{word!r} is not a single known token of this tokenizer (it tokenises to {pieces})")
    return int(ids[0])
