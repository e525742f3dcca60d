"""FAST action tokens on real expert chunks: round trip within the quantisation bound, compression,
persistence, and clear errors for sequences that do not decode."""

from __future__ import annotations

import numpy as np
import pytest

from anchoralign.data.fast_tokenizer import FastDecodeError, FastTokenizer, dataset_chunks

K, D = 8, 7


@pytest.fixture(scope="module")
def expert_chunks(tmp_path_factory):
    """Normalised chunks of 3 scripted-expert episodes of the embedded world (16 px: images unused)."""
    from anchoralign.data.collect import collect_demos
    from anchoralign.data.lerobot.reader import LeRobotSource
    from anchoralign.data.normalize import NormStats

    root = tmp_path_factory.mktemp("demos") / "tabletop"
    collect_demos(n_episodes=3, out=root, seed=0, image_size=16, progress=False)
    src = LeRobotSource(root=root)
    stats = NormStats.from_source(src)
    return dataset_chunks(src, stats, K, [0, 1]), dataset_chunks(src, stats, K, [2])


@pytest.mark.mujoco
def test_round_trip_on_expert_chunks_is_within_the_quantisation_bound(expert_chunks):
    fit_on, unseen = expert_chunks
    assert fit_on.shape[1:] == (K, D) and len(fit_on) > 100 and np.abs(fit_on).max() <= 1
    tok = FastTokenizer.fit(fit_on, scale=10.0, vocab_size=256)
    bound = 0.5 / 10.0 * np.sqrt(K)  # per-coefficient rounding 0.5/scale, kept in L2 by the orthonormal IDCT
    for chunks in (fit_on, unseen):  # an episode the BPE never saw decodes as well
        ids = tok.encode_batch(chunks)
        rec = np.stack([tok.decode(i) for i in ids])
        err = np.abs(rec - chunks)
        assert err.max() <= bound
        assert err.mean() < 0.03  # typical error far below the bound (rounding errors do not align)
        assert np.mean([len(i) for i in ids]) < K * D / 2  # >= 2x fewer tokens than values
    # a finer scale shrinks the error by the same factor
    fine = FastTokenizer.fit(fit_on, scale=100.0, vocab_size=1024)
    rec = np.stack([fine.decode(i) for i in fine.encode_batch(unseen)])
    assert np.abs(rec - unseen).max() <= 0.5 / 100.0 * np.sqrt(K)


@pytest.mark.mujoco
def test_bpe_compresses_more_with_a_larger_vocabulary(expert_chunks):
    fit_on, _ = expert_chunks
    n = {v: np.mean([len(i) for i in FastTokenizer.fit(fit_on, vocab_size=v).encode_batch(fit_on)]) for v in (100, 512)}
    assert n[512] < n[100] < K * D


@pytest.mark.mujoco
def test_saved_and_payload_tokenizers_encode_identically(expert_chunks, tmp_path):
    fit_on, unseen = expert_chunks
    tok = FastTokenizer.fit(fit_on)
    loaded = FastTokenizer.load(tok.save(tmp_path / "fast"))
    again = FastTokenizer.from_dict(tok.to_dict())
    ids = tok.encode_batch(unseen)
    assert loaded.encode_batch(unseen) == ids == again.encode_batch(unseen)
    assert loaded.config == tok.config and loaded.vocab_size == tok.vocab_size
    with pytest.raises(FileNotFoundError, match="fast_config.json is missing"):
        FastTokenizer.load(tmp_path)


@pytest.mark.mujoco
def test_undecodable_sequences_raise_a_clear_error(expert_chunks):
    fit_on, _ = expert_chunks
    tok = FastTokenizer.fit(fit_on)
    ids = tok.encode(fit_on[0])
    with pytest.raises(FastDecodeError, match="needs exactly 56"):
        tok.decode(ids[:-1] if len(ids) > 1 else [])
    with pytest.raises(FastDecodeError, match="needs exactly 56"):
        tok.decode(ids + ids)
    with pytest.raises(FastDecodeError, match=f"token id {tok.vocab_size} is not in the FAST vocabulary"):
        tok.decode([tok.vocab_size])
    with pytest.raises(FastDecodeError, match="not in the FAST vocabulary"):
        tok.decode([-1])
    bad = fit_on[:1].copy()
    bad[0, 3, 2] = 1.7
    with pytest.raises(ValueError, match="1.7000 .*step 3, dim 2.* normalise first"):
        tok.encode_batch(bad)
    with pytest.raises(ValueError, match="below the alphabet"):
        FastTokenizer.fit(fit_on, scale=10.0, vocab_size=50)
