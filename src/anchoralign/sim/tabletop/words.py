"""Every word the tabletop world emits: the tiny VLM's tokenizer vocabulary is built from it.

Apart from `vocabulary.py` because it reads the VQA templates (`vqa.py`), which build on the
vocabulary: kept there, the two modules would import each other.
"""

from __future__ import annotations

from . import vqa
from .vocabulary import (COLOURS, DIRECTION_WORDS, NUMBER_WORDS, PLATE_COLOURS, SCATTER_WORDS, SHAPES, instruction_for,
                         tokenize_words)


def world_words() -> list[str]:
    """Every word of instructions, VQA questions, answers and captions, sorted and unique.

    The tiny VLM's word-level tokenizer is built from this list, so any text the world emits must
    tokenise (with `tokenize_words`) into these words; tests check that on a generated corpus.
    """
    words: set[str] = set()
    for c in COLOURS + PLATE_COLOURS:
        for s in SHAPES:
            words.update(tokenize_words(instruction_for(c, s, c)))
            words.update(tokenize_words(instruction_for(c, s)))
    words.update(COLOURS, PLATE_COLOURS, SHAPES, DIRECTION_WORDS, SCATTER_WORDS, NUMBER_WORDS)
    for text in vqa.template_texts():
        words.update(tokenize_words(text))
    return sorted(words)
