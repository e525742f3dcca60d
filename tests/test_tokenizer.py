"""The tiny VLM's word-level tokenizer: every world word one token, HF round trip, clear errors."""

import pytest

from anchoralign.models.backbones.tokenizer import (
    DIRECTION_WORDS, SCATTER_WORDS, SPECIAL_TOKENS, build_tiny_tokenizer, build_word_tokenizer, load_tokenizer,
    single_token_id, tiny_vocabulary_words,
)
from anchoralign.sim.tabletop import world_words
from anchoralign.sim.tabletop.vocabulary import instruction_for, tokenize_words


@pytest.fixture(scope="module")
def tok():
    return build_tiny_tokenizer()


def test_direction_and_scatter_words_are_single_distinct_tokens(tok):
    ids = [single_token_id(tok, w) for w in DIRECTION_WORDS + SCATTER_WORDS]
    assert len(set(ids)) == 12
    assert all(i >= len(SPECIAL_TOKENS) for i in ids)


def test_every_world_word_is_one_known_token(tok):
    words = world_words()
    assert len(words) > 30
    ids = [single_token_id(tok, w) for w in words]
    assert len(set(ids)) == len(words)
    assert len(tok) == len(SPECIAL_TOKENS) + len(tiny_vocabulary_words())


def test_split_rule_matches_the_world_tokenizer(tok):
    text = "Pick up the Pink ball and place it on the white plate?"
    ids = tok(text, add_special_tokens=False)["input_ids"]
    assert tok.convert_ids_to_tokens(ids) == tokenize_words(text)
    assert tok.unk_token_id not in tok(instruction_for("cyan", "can", "black"), add_special_tokens=False)["input_ids"]


def test_special_tokens_and_padding_side(tok):
    ids = tok("<|im_start|> user what ? <|im_end|>", add_special_tokens=False)["input_ids"]
    assert ids[0] == tok.convert_tokens_to_ids("<|im_start|>") and ids[-1] == tok.convert_tokens_to_ids("<|im_end|>")
    assert tok.pad_token_id == 0 and tok.padding_side == "left"
    batch = tok(["red", "the red mug"], padding=True, add_special_tokens=False)
    assert batch["input_ids"][0][:2] == [0, 0] and batch["attention_mask"][0] == [0, 0, 1]


def test_hf_round_trip_keeps_ids(tok, tmp_path):
    tok.save_pretrained(str(tmp_path))
    assert (tmp_path / "tokenizer.json").exists()
    back = load_tokenizer(tmp_path)
    text = "what action should the robot take to pick up the cyan bowl ?"
    assert back(text, add_special_tokens=False)["input_ids"] == tok(text, add_special_tokens=False)["input_ids"]
    assert back.decode(tok("the red mug", add_special_tokens=False)["input_ids"]) == "the red mug"


def test_unknown_or_multi_token_words_raise(tok):
    with pytest.raises(ValueError, match="not a single known token"):
        single_token_id(tok, "xylophone")
    with pytest.raises(ValueError, match="not a single known token"):
        single_token_id(tok, "red mug")
    with pytest.raises(ValueError, match="lower-case single tokens"):
        build_word_tokenizer(["ok", "two words"])
    with pytest.raises(FileNotFoundError, match="no HF tokenizer"):
        load_tokenizer("/nonexistent/tokenizer")
