"""Tokenizer: train -> save -> load round trip; HF directories load the same way."""

import numpy as np
import pytest

from svm_jax.text.tokenizer import SPECIAL_TOKENS, encode, load_tokenizer, train_tokenizer

CORPUS = [
    "Pick up the red cube and place it on the blue plate.",
    "Move the green block to the left of the bowl.",
    "Stack the yellow cube on top of the red cube.",
    "Push the blue cylinder forward.",
    "put the purple sphere in the bowl",
] * 4


@pytest.fixture(scope="module")
def tok_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("tok")
    train_tokenizer(CORPUS, 120, out)
    return out


def test_trained_tokenizer_has_t5_special_ids(tok_dir):
    tok = load_tokenizer(tok_dir)
    assert (tok.pad_token, tok.eos_token, tok.unk_token, tok.bos_token) == SPECIAL_TOKENS
    assert (tok.pad_token_id, tok.eos_token_id, tok.unk_token_id, tok.bos_token_id) == (0, 1, 2, 3)
    assert len(tok) <= 120


def test_tokenizer_round_trip_gives_same_ids_and_lower_cases(tmp_path):
    trained = train_tokenizer(CORPUS, 120, tmp_path / "tok")
    reloaded = load_tokenizer(tmp_path / "tok")
    texts = ["PICK UP the Red Cube", "stack the yellow cube on the bowl"]
    a, ma = encode(trained, texts, 12)
    b, mb = encode(reloaded, texts, 12)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ma, mb)
    assert reloaded.decode(b[0], skip_special_tokens=True) == "pick up the red cube"


def test_encode_pads_and_ends_every_row_with_eos(tok_dir):
    tok = load_tokenizer(tok_dir)
    long = " ".join(CORPUS[:3])
    ids, mask = encode(tok, ["push the blue cylinder", long], 8)
    assert ids.dtype == np.int32 and mask.dtype == np.int32 and ids.shape == mask.shape == (2, 8)
    n = mask.sum(1)
    assert n[0] < 8 and n[1] == 8  # the long text is truncated
    for row, length in enumerate(n):
        assert ids[row, length - 1] == tok.eos_token_id
        assert (ids[row, length:] == tok.pad_token_id).all()
        assert (mask[row, :length] == 1).all()


def test_ensure_eos_appends_end_token_when_tokenizer_adds_none(tok_dir):
    tok = load_tokenizer(tok_dir)
    ids, mask = encode(tok, ["push the blue cylinder"], 10, add_special_tokens=False)
    length = mask.sum()
    assert ids[0, length - 1] == tok.eos_token_id
    text = ["push the blue cylinder"]
    plain, _ = encode(tok, text, 10, add_special_tokens=False, ensure_eos=False)
    assert tok.eos_token_id not in plain[0]


def test_hf_format_directory_loads_through_load_tokenizer(tmp_path):
    from transformers import BertTokenizerFast

    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "pick", "the", "red", "cube", "up"]
    vocab = {w: i for i, w in enumerate(words)}
    BertTokenizerFast(vocab=vocab).save_pretrained(tmp_path / "bert")
    tok = load_tokenizer(tmp_path / "bert")
    ids, mask = encode(tok, ["Pick up the red cube"], 8, ensure_eos=False)
    expected = ["[CLS]", "pick", "up", "the", "red", "cube", "[SEP]", "[PAD]"]
    assert ids[0].tolist() == [vocab[w] for w in expected]
    assert mask[0].tolist() == [1] * 7 + [0]


def test_missing_tokenizer_directory_error_names_the_path(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_tokenizer(missing)


def test_training_twice_on_one_corpus_gives_the_same_vocabulary(tmp_path):
    a = train_tokenizer(CORPUS, 120, tmp_path / "a").get_vocab()
    b = train_tokenizer(CORPUS, 120, tmp_path / "b").get_vocab()
    assert a == b
