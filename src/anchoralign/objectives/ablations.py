"""Target-word tables for L_align: the real one and the paper's regularization controls.

Appendix "Alignment vs. Regularization": both controls keep the loss surface of L_align
(same classes, same ignore mask, same update frequency) and change only the lookup table
from motion class to target token.
- Shuffle: a fixed derangement of the six direction words.
- Scatter: each class mapped one-to-one to a fixed meaningless word.
"""

from __future__ import annotations

from typing import Mapping

from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS, SCATTER_WORDS

SHUFFLE_MAP: Mapping[str, str] = {
    "forward": "right",
    "backward": "down",
    "left": "forward",
    "right": "up",
    "up": "left",
    "down": "backward",
}
# forward -> purple, backward -> seven, left -> today, right -> music, up -> tree, down -> math
SCATTER_MAP: Mapping[str, str] = dict(zip(DIRECTION_WORDS, SCATTER_WORDS, strict=True))
ABLATIONS: dict[str, Mapping[str, str]] = {
    "none": {w: w for w in DIRECTION_WORDS},
    "shuffle": SHUFFLE_MAP,
    "scatter": SCATTER_MAP,
}


def target_words(ablation: str) -> tuple[str, ...]:
    """The target word for each direction class, in class order."""
    if ablation not in ABLATIONS:
        raise ValueError(f"unknown ablation '{ablation}': choose one of {sorted(ABLATIONS)} (ablation=none|shuffle|scatter)")
    table = ABLATIONS[ablation]
    return tuple(table[w] for w in DIRECTION_WORDS)


def is_derangement(mapping: Mapping[str, str]) -> bool:
    """A permutation of its keys with no fixed point."""
    return sorted(mapping.values()) == sorted(mapping) and all(k != v for k, v in mapping.items())


def target_token_ids(ablation: str, token_id) -> list[int]:
    """Token ids of the class targets; `token_id(word)` must raise ValueError when `word`
    is not a single token of the backbone's tokenizer."""
    ids = []
    for cls, word in zip(DIRECTION_WORDS, target_words(ablation)):
        try:
            ids.append(int(token_id(word)))
        except (ValueError, KeyError) as e:
            raise ValueError(
                f"ablation '{ablation}': target word '{word}' (class '{cls}') is not a single token of the "
                f"backbone's tokenizer ({e}); L_align needs one token per class: use a backbone whose "
                "vocabulary has it or change the ablation") from e
    if len(set(ids)) != len(ids):
        raise ValueError(f"ablation '{ablation}': target words {target_words(ablation)} map to repeated token ids {ids}")
    return ids


assert is_derangement(SHUFFLE_MAP), "SHUFFLE_MAP must be a derangement (paper appendix)"
