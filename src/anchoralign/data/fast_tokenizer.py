"""FAST action tokens (Pertsch et al. 2025): DCT per action dimension, scale and round, then a BPE.

    encode: chunk [K, D] (normalised) -> DCT-II along time per dimension (orthonormal, scipy.fft)
            -> round(coeff * scale) -> flatten low frequency first ([f0 d0..dD-1, f1 d0.., ...])
            -> one character per integer -> BPE ids (the `tokenizers` library)
    decode: ids -> characters -> integers -> [K, D] / scale -> inverse DCT

Decoding inverts encoding up to the rounding: per coefficient the error is at most 0.5 / scale, and
the orthonormal inverse DCT keeps that error's L2 norm, so per action value it is at most
0.5 / scale * sqrt(K) (measured on the embedded demos: see the closing note of issue 19).

The alphabet covers every integer an in-range chunk can produce, not only those seen in the fitting
chunks: normalised actions lie in [-1, 1] (q01/q99 with clipping; the gripper in [0, 1]), and an
orthonormal DCT-II coefficient is bounded by sqrt(2K) * max|x| (sqrt(K) for the DC term). So a chunk
of an unseen episode always encodes; a chunk outside [-1, 1] is refused, naming the offending value.

The BPE runs without normaliser or pre-tokeniser (the whole chunk is one "word", so merges span
dimensions and frequencies, as in FAST), over characters from the CJK block (U+4E00..): none of them
is whitespace or a control character that a tokenizer could treat specially.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

CHAR_BASE = 0x4E00  # first character of the alphabet (CJK Unified Ideographs: 20,992 plain letters)
CONFIG_FILE, BPE_FILE = "fast_config.json", "bpe_tokenizer.json"
FORMAT = "anchoralign-fast"


class FastDecodeError(ValueError):
    """A token sequence that does not decode to a [K, D] chunk (what a sampled sequence can be)."""


@dataclass(frozen=True)
class FastConfig:
    chunk_size: int  # K
    action_dim: int  # D
    scale: float = 10.0  # FAST's default: the quantisation step of a DCT coefficient is 1 / scale
    vocab_size: int = 256  # the BPE's upper bound (alphabet + merges); FAST uses 1024 on larger datasets
    value_bound: float = 1.0  # max |action| the alphabet must cover (normalised actions: 1)

    def __post_init__(self):
        if self.chunk_size < 1 or self.action_dim < 1:
            raise ValueError(f"FAST needs chunk_size >= 1 and action_dim >= 1, got {self.chunk_size}, {self.action_dim}")
        if not self.scale > 0:
            raise ValueError(f"fast.scale must be > 0, got {self.scale}")
        if self.vocab_size < self.alphabet_size:
            raise ValueError(f"fast.vocab_size={self.vocab_size} is below the alphabet of {self.alphabet_size} quantised "
                             f"values (K={self.chunk_size}, scale={self.scale}); raise fast.vocab_size or lower fast.scale")

    @property
    def max_int(self) -> int:
        """The largest |round(coeff * scale)| of a chunk with |x| <= value_bound."""
        return int(math.ceil(self.value_bound * math.sqrt(2 * self.chunk_size) * self.scale))

    @property
    def alphabet_size(self) -> int:
        return 2 * self.max_int + 1


def dct_ints(chunks: np.ndarray, scale: float) -> np.ndarray:
    """[N, K, D] -> the rounded, scaled DCT coefficients [N, K, D] (int64), DCT along K."""
    from scipy.fft import dct

    return np.rint(dct(np.asarray(chunks, np.float64), type=2, axis=1, norm="ortho") * scale).astype(np.int64)


def idct_values(coeffs: np.ndarray, scale: float) -> np.ndarray:
    from scipy.fft import idct

    return idct(np.asarray(coeffs, np.float64) / scale, type=2, axis=-2, norm="ortho")


class FastTokenizer:
    """A fitted FAST tokenizer: `encode(chunk) -> ids`, `decode(ids) -> chunk`, `save`/`load`."""

    def __init__(self, config: FastConfig, bpe):
        self.config = config
        self.bpe = bpe  # tokenizers.Tokenizer (BPE model)

    # --- fitting ---------------------------------------------------------------------------------
    @classmethod
    def fit(cls, chunks: np.ndarray, scale: float = 10.0, vocab_size: int = 256) -> "FastTokenizer":
        """Train the BPE on `chunks` [N, K, D] (normalised, in [-1, 1])."""
        from tokenizers import Tokenizer, models, trainers

        chunks = np.asarray(chunks, np.float64)
        if chunks.ndim != 3 or len(chunks) == 0:
            raise ValueError(f"FAST fitting needs chunks [N, K, D] with N >= 1, got shape {chunks.shape}")
        cfg = FastConfig(chunk_size=chunks.shape[1], action_dim=chunks.shape[2], scale=float(scale),
                         vocab_size=int(vocab_size))
        tok = cls(cfg, None)
        texts = [tok._text(c) for c in tok._ints(chunks)]
        bpe = Tokenizer(models.BPE())  # no unk token: the alphabet is complete, an unknown char is a bug
        alphabet = [chr(CHAR_BASE + i) for i in range(cfg.alphabet_size)]
        trainer = trainers.BpeTrainer(vocab_size=cfg.vocab_size, min_frequency=2, show_progress=False,
                                      special_tokens=[], initial_alphabet=alphabet, limit_alphabet=cfg.alphabet_size,
                                      max_token_length=cfg.chunk_size * cfg.action_dim)
        bpe.train_from_iterator(texts, trainer=trainer)
        tok.bpe = bpe
        missing = [c for c in alphabet if bpe.token_to_id(c) is None]
        if missing:  # initial_alphabet guarantees it; a tokenizers version that drops it must not pass silently
            raise RuntimeError(f"the fitted BPE lacks {len(missing)} alphabet characters; cannot encode every chunk")
        return tok

    # --- encoding --------------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        """Number of token ids actually used (ids are 0 .. vocab_size - 1)."""
        return int(self.bpe.get_vocab_size())

    def _ints(self, chunks: np.ndarray) -> np.ndarray:
        c = self.config
        chunks = np.asarray(chunks, np.float64)
        if chunks.shape[1:] != (c.chunk_size, c.action_dim):
            raise ValueError(f"FAST tokenizer fitted on [{c.chunk_size}, {c.action_dim}] chunks, got {chunks.shape[1:]}")
        big = np.abs(chunks) > c.value_bound + 1e-6
        if big.any():
            n, k, d = np.argwhere(big)[0]
            raise ValueError(f"action value {chunks[n, k, d]:.4f} (chunk {n}, step {k}, dim {d}) is outside "
                             f"[-{c.value_bound}, {c.value_bound}]: FAST encodes normalised actions; normalise first")
        return dct_ints(chunks, c.scale)

    def _text(self, ints: np.ndarray) -> str:
        # [K, D] row-major = low frequency first, every dimension of one frequency together
        return "".join(chr(CHAR_BASE + self.config.max_int + int(v)) for v in ints.reshape(-1))

    def encode(self, chunk: np.ndarray) -> list[int]:
        return self.encode_batch(np.asarray(chunk)[None])[0]

    def encode_batch(self, chunks: np.ndarray) -> list[list[int]]:
        texts = [self._text(c) for c in self._ints(chunks)]
        return [e.ids for e in self.bpe.encode_batch(texts)]

    # --- decoding --------------------------------------------------------------------------------
    def decode(self, ids: Sequence[int]) -> np.ndarray:
        """ids -> [K, D]; FastDecodeError when they are not a valid chunk (unknown id, wrong length)."""
        c = self.config
        pieces = []
        for i in ids:
            piece = self.bpe.id_to_token(int(i)) if 0 <= int(i) < self.vocab_size else None
            if piece is None:
                raise FastDecodeError(f"token id {int(i)} is not in the FAST vocabulary (0..{self.vocab_size - 1})")
            pieces.append(piece)
        vals = np.array([ord(ch) - CHAR_BASE - c.max_int for ch in "".join(pieces)], np.int64)
        n = c.chunk_size * c.action_dim
        if len(vals) != n:
            raise FastDecodeError(f"{len(list(ids))} tokens decode to {len(vals)} DCT coefficients; a "
                                  f"[{c.chunk_size}, {c.action_dim}] chunk needs exactly {n}")
        return idct_values(vals.reshape(c.chunk_size, c.action_dim), c.scale)

    # --- persistence -----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-able: the config and the BPE (what a checkpoint stores)."""
        return {"format": FORMAT, "config": asdict(self.config), "bpe": json.loads(self.bpe.to_str())}

    @classmethod
    def from_dict(cls, d: dict) -> "FastTokenizer":
        from tokenizers import Tokenizer

        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"not a FAST tokenizer payload (format {d.get('format') if isinstance(d, dict) else d!r}, "
                             f"expected {FORMAT!r})")
        return cls(FastConfig(**d["config"]), Tokenizer.from_str(json.dumps(d["bpe"])))

    def save(self, folder: str | Path) -> Path:
        """A plain folder: fast_config.json + bpe_tokenizer.json (the `tokenizers` format)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / CONFIG_FILE).write_text(json.dumps({"format": FORMAT, "config": asdict(self.config)}, indent=2))
        self.bpe.save(str(folder / BPE_FILE))
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "FastTokenizer":
        from tokenizers import Tokenizer

        folder = Path(folder)
        for f in (CONFIG_FILE, BPE_FILE):
            if not (folder / f).is_file():
                raise FileNotFoundError(f"{folder} is not a saved FAST tokenizer: {f} is missing")
        meta = json.loads((folder / CONFIG_FILE).read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{folder / CONFIG_FILE} has format {meta.get('format')!r}, expected {FORMAT!r}")
        return cls(FastConfig(**meta["config"]), Tokenizer.from_file(str(folder / BPE_FILE)))


def dataset_chunks(source, norm_stats, chunk_size: int, episodes: Iterable[int]) -> np.ndarray:
    """Every normalised [K, 7] chunk of `episodes` (indices past an episode's end repeat its last
    action, as ChunkDataset's), stacked [N, K, 7]: what FAST is fitted on."""
    out = []
    for ep in episodes:
        acts = norm_stats.normalize_action(np.asarray(source.actions(int(ep)), np.float32))
        T = len(acts)
        idx = np.minimum(np.arange(T)[:, None] + np.arange(int(chunk_size))[None], T - 1)
        out.append(acts[idx])
    if not out:
        raise ValueError("no episodes to fit the FAST tokenizer on (the train split is empty)")
    return np.concatenate(out).astype(np.float64)
