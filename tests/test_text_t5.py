"""T5 encoder and decoder against transformers' PyTorch T5 on small random checkpoints."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.config import TextConfig
from svm_jax.text import api
from svm_jax.text.checkpoint import load_checkpoint
from svm_jax.text.t5 import T5EncoderModel, relative_position_bucket

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

VOCAB, L, T = 64, 12, 7


def _hf_config(**changes):
    kw = dict(
        vocab_size=VOCAB,
        d_model=32,
        d_kv=8,
        d_ff=48,
        num_layers=2,
        num_decoder_layers=3,
        num_heads=4,
        relative_attention_num_buckets=8,
        relative_attention_max_distance=20,
        dropout_rate=0.0,
        decoder_start_token_id=0,
    )
    return transformers.T5Config(**{**kw, **changes})


def _inputs(seed=0):
    """ids [3, L] with right padding (rows of 12, 8 and 5 real tokens), mask, decoder ids."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(2, VOCAB, (3, L))
    mask = (np.arange(L)[None] < np.array([L, 8, 5])[:, None]).astype(np.int64)
    dec = rng.integers(2, VOCAB, (3, T))
    dec[:, 0] = 0
    return ids, mask, dec


def _rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("ff", ["relu", "gated-gelu"])
def test_encoder_matches_transformers_t5_encoder_model(tmp_path, ff):
    torch.manual_seed(0)
    hf = transformers.T5EncoderModel(_hf_config(feed_forward_proj=ff)).eval()
    hf.save_pretrained(tmp_path)
    ids, mask, _ = _inputs()
    with torch.no_grad():
        want = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask))
    ours = load_checkpoint(tmp_path)
    assert isinstance(ours, T5EncoderModel)
    got = ours(jnp.asarray(ids), jnp.asarray(mask))
    assert _rel_err(got, want.last_hidden_state.numpy()) < 1e-4


@pytest.mark.parametrize("ff,tie", [("relu", True), ("gated-gelu", True), ("relu", False)], ids=str)
def test_decoder_logits_match_t5_for_conditional_generation(tmp_path, ff, tie):
    """tie=False: transformers >= 5 still ties lm_head but drops the d_model**-0.5 scale."""
    torch.manual_seed(0)
    hf = transformers.T5ForConditionalGeneration(
        _hf_config(feed_forward_proj=ff, tie_word_embeddings=tie)
    ).eval()
    hf.save_pretrained(tmp_path)
    ids, mask, dec = _inputs(1)
    with torch.no_grad():
        want = hf(
            input_ids=torch.tensor(ids),
            attention_mask=torch.tensor(mask),
            decoder_input_ids=torch.tensor(dec),
        ).logits.numpy()
    ours = load_checkpoint(tmp_path)
    assert ours.config.scale_decoder_outputs == hf.config.scale_decoder_outputs
    got = ours(jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(dec))
    assert got.shape == (3, T, VOCAB)
    assert _rel_err(got, want) < 1e-4


def _lively_seq2seq():
    """A random T5 whose greedy output varies (larger decoder weights) and stops early."""
    torch.manual_seed(0)
    # symmetric stacks: transformers 5's generate cache breaks when the decoder is deeper
    cfg = _hf_config(decoder_start_token_id=3, num_decoder_layers=2)
    hf = transformers.T5ForConditionalGeneration(cfg).eval()
    with torch.no_grad():
        for p in hf.decoder.parameters():
            if p.ndim == 2:
                p.mul_(3.0)
    return hf


def _hf_greedy(hf, ids, mask, n):
    with torch.no_grad():
        out = hf.generate(
            input_ids=torch.tensor(ids),
            attention_mask=torch.tensor(mask),
            max_new_tokens=n,
            do_sample=False,
            num_beams=1,
        )
    return out.numpy()


def test_jitted_greedy_decode_matches_transformers_generate(tmp_path):
    hf = _lively_seq2seq()
    ids, mask, _ = _inputs(2)
    n = 10
    first = _hf_greedy(hf, ids, mask, n)
    eos = int(first[1, 4])  # a token row 1 emits mid-way: with it as eos, rows stop early
    hf.config.eos_token_id = hf.generation_config.eos_token_id = eos
    hf.save_pretrained(tmp_path)
    want = _hf_greedy(hf, ids, mask, n)
    graphdef, state = nnx.split(load_checkpoint(tmp_path))

    @jax.jit
    def run(state, ids, mask):
        enc, _ = api.encode_text(graphdef, state, ids, mask)
        return api.generate(graphdef, state, enc, mask, n)

    got = np.asarray(run(state, jnp.asarray(ids), jnp.asarray(mask)))
    assert got.shape == (3, n + 1)
    np.testing.assert_array_equal(got[:, : want.shape[1]], want)
    assert (got[:, want.shape[1] :] == hf.config.pad_token_id).all()
    assert (want == hf.config.pad_token_id).any()  # some row stopped at eos and was padded


def test_relative_position_buckets_match_transformers():
    from transformers.models.t5.modeling_t5 import T5Attention

    rel = np.arange(-300, 301)[None, :]
    for bidirectional in (True, False):
        for buckets, distance in [(32, 128), (8, 20), (16, 64)]:
            want = T5Attention._relative_position_bucket(
                torch.tensor(rel), bidirectional, buckets, distance
            ).numpy()
            got = relative_position_bucket(rel, bidirectional, buckets, distance)
            np.testing.assert_array_equal(got, want)


def test_position_bias_lives_only_in_the_first_block():
    model = api.build_seq2seq(TextConfig(), rngs=nnx.Rngs(0))
    for stack in (model.encoder, model.decoder):
        owners = [b.layer[0].SelfAttention.has_bias for b in stack.block]
        assert owners == [True] + [False] * (len(owners) - 1)
        assert not hasattr(stack.block[1].layer[0].SelfAttention, "relative_attention_bias")


def test_encoder_loads_from_a_seq2seq_checkpoint_ignoring_its_decoder(tmp_path):
    torch.manual_seed(0)
    cfg = _hf_config()
    hf = transformers.T5ForConditionalGeneration(copy.deepcopy(cfg)).eval()
    hf.save_pretrained(tmp_path)
    ids, mask, _ = _inputs()
    with torch.no_grad():
        want = hf.encoder(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask))
    ours = load_checkpoint(tmp_path, "T5EncoderModel")
    assert (
        _rel_err(ours(jnp.asarray(ids), jnp.asarray(mask)), want.last_hidden_state.numpy()) < 1e-4
    )
