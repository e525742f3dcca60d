"""Direction labels on hand-made chunks: signs, ties, the τ boundary, padding."""

import pytest
import torch

from anchoralign.objectives.ablations import (SCATTER_MAP, SHUFFLE_MAP, is_derangement, target_token_ids,
                                              target_words)
from anchoralign.objectives.labels import DIRECTION_WORDS, direction_labels

F, BK, L, R, U, D = range(6)


def chunk(*steps, K=None):
    """[1, K, 7] from translation triples (rotation 0, gripper 1)."""
    rows = [list(s) + [0, 0, 0, 1] for s in steps]
    return torch.tensor([rows], dtype=torch.float32)


def test_class_order():
    assert DIRECTION_WORDS == ("forward", "backward", "left", "right", "up", "down")


@pytest.mark.parametrize("v,label", [
    ((0.5, 0, 0), F), ((-0.5, 0, 0), BK), ((0, 0.5, 0), L), ((0, -0.5, 0), R), ((0, 0, 0.5), U), ((0, 0, -0.5), D),
    ((0.3, -0.4, 0.1), R), ((0.1, 0.2, -0.9), D), ((-0.6, 0.5, 0.59), BK),
])
def test_signs_and_dominant_axis(v, label):
    a = chunk(*[v] * 8)
    assert direction_labels(a).tolist() == [label]


def test_mean_over_chunk_not_first_step():
    # first step moves left, but the chunk's mean moves forward
    a = chunk((0, 0.9, 0), *[(0.6, 0, 0)] * 7)
    assert direction_labels(a).tolist() == [F]


@pytest.mark.parametrize("v,label", [
    ((0.3, 0.3, 0), F), ((-0.3, 0.3, 0.3), BK), ((0, -0.3, 0.3), R), ((0, 0.3, -0.3), L), ((0.2, -0.2, -0.2), F),
])
def test_ties_prefer_x_then_y(v, label):
    assert direction_labels(chunk(*[v] * 4)).tolist() == [label]


def test_tau_boundary():
    # exactly at tau is kept (the filter drops ||v|| < tau), just below is ignored
    a = torch.cat([chunk(*[(0.15, 0, 0)] * 8), chunk(*[(0.1499, 0, 0)] * 8), chunk(*[(0, 0, 0)] * 8),
                   chunk(*[(0.09, 0.09, 0.09)] * 8)])  # norm 0.156 > tau although every axis < tau
    assert direction_labels(a, tau=0.15).tolist() == [F, -100, -100, F]
    assert direction_labels(a, tau=0.2).tolist() == [-100, -100, -100, -100]


def test_padding_left_out_of_the_mean():
    # 3 real steps move up (0.3); 5 padded steps repeat a big backward motion that must not count
    steps = [(0, 0, 0.3)] * 3 + [(-1.0, 0, 0)] * 5
    a = chunk(*steps)
    pad = torch.tensor([[False] * 3 + [True] * 5])
    assert direction_labels(a).tolist() == [BK]
    assert direction_labels(a, is_pad=pad).tolist() == [U]
    # the mean is over the 3 valid steps (0.3), not divided by K=8 (0.1125 < tau)
    assert direction_labels(a, tau=0.25, is_pad=pad).tolist() == [U]
    # a chunk with no valid step is ignored
    assert direction_labels(a, is_pad=torch.ones(1, 8, dtype=torch.bool)).tolist() == [-100]


def test_batch_and_bad_input():
    a = torch.cat([chunk(*[(0, 0, -0.4)] * 8), chunk(*[(0.0, 0.01, 0)] * 8)])
    out = direction_labels(a)
    assert out.dtype == torch.long and out.tolist() == [D, -100]
    for tau in (0, -0.1):
        with pytest.raises(ValueError, match="tau must be > 0"):
            direction_labels(a, tau=tau)
    with pytest.raises(ValueError, match="is_pad"):
        direction_labels(a, is_pad=torch.zeros(2, 3, dtype=torch.bool))


def test_shuffle_is_a_derangement_and_tables_match_paper():
    assert is_derangement(SHUFFLE_MAP)
    assert target_words("shuffle") == ("right", "down", "forward", "up", "left", "backward")
    assert target_words("scatter") == ("purple", "seven", "today", "music", "tree", "math")
    assert target_words("none") == DIRECTION_WORDS
    assert not is_derangement(SCATTER_MAP)  # not a permutation of the direction words at all
    assert not is_derangement({w: w for w in DIRECTION_WORDS})
    with pytest.raises(ValueError, match="unknown ablation 'swap'"):
        target_words("swap")


def test_target_words_must_be_single_tokens():
    vocab = {w: i for i, w in enumerate(DIRECTION_WORDS + ("purple", "seven", "today", "music", "tree"))}

    def token_id(word):
        if word not in vocab:
            raise ValueError(f"{word!r} is not a single token")
        return vocab[word]

    assert target_token_ids("none", token_id) == [0, 1, 2, 3, 4, 5]
    assert target_token_ids("shuffle", token_id) == [3, 5, 0, 4, 2, 1]
    with pytest.raises(ValueError, match="'math'.*'down'.*not a single token"):
        target_token_ids("scatter", token_id)
