"""CLIP text encoder against transformers' CLIPTextModelWithProjection."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax.text import api
from svm_jax.text.checkpoint import load_checkpoint
from svm_jax.text.clip import CLIPTextModelWithProjection, end_token_index

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

VOCAB, L = 70, 10


def _hf_model(path, **changes):
    kw = dict(
        vocab_size=VOCAB,
        hidden_size=32,
        intermediate_size=48,
        projection_dim=16,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=16,
        pad_token_id=0,
        bos_token_id=3,
        eos_token_id=1,
    )
    torch.manual_seed(0)
    hf = transformers.CLIPTextModelWithProjection(transformers.CLIPTextConfig(**{**kw, **changes}))
    hf.eval().save_pretrained(path)
    return hf


def _inputs(eos):
    """ids [3, L]: bos, words, eos, then padding (row 2's padding is eos itself)."""
    rng = np.random.default_rng(0)
    ids = rng.integers(4, VOCAB - 1, (3, L))
    ids[:, 0] = 3
    lengths = np.array([L, 6, 4])
    for row, n in enumerate(lengths):
        ids[row, n - 1] = eos
        ids[row, n:] = eos if row == 2 else 0
    mask = (np.arange(L)[None] < lengths[:, None]).astype(np.int64)
    return ids, mask


def _rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("act", ["quick_gelu", "gelu"])
def test_clip_text_matches_transformers_with_projection(tmp_path, act):
    hf = _hf_model(tmp_path, hidden_act=act)
    ids, mask = _inputs(eos=1)
    with torch.no_grad():
        want = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask))
    ours = load_checkpoint(tmp_path)
    assert isinstance(ours, CLIPTextModelWithProjection)
    states, embeds = ours(jnp.asarray(ids), jnp.asarray(mask))
    assert embeds.shape == (3, 16)
    assert _rel_err(states, want.last_hidden_state.numpy()) < 1e-4
    assert _rel_err(embeds, want.text_embeds.numpy()) < 1e-4


def test_legacy_eos_id_2_pools_at_the_largest_id_like_transformers(tmp_path):
    hf = _hf_model(tmp_path, eos_token_id=2)
    ids, mask = _inputs(eos=VOCAB - 1)  # OpenAI's end token is the top of the vocabulary
    with torch.no_grad():
        want = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask)).text_embeds
    ours = load_checkpoint(tmp_path)
    np.testing.assert_array_equal(end_token_index(jnp.asarray(ids), 2), [L - 1, 5, 3])
    assert _rel_err(ours(jnp.asarray(ids), jnp.asarray(mask))[1], want.numpy()) < 1e-4


def test_pooling_takes_the_first_eos_when_padding_is_eos():
    ids, _ = _inputs(eos=1)
    np.testing.assert_array_equal(end_token_index(jnp.asarray(ids), 1), [L - 1, 5, 3])


def test_pooled_embedding_is_jittable_through_split_and_merge(tmp_path):
    hf = _hf_model(tmp_path)
    ids, mask = _inputs(eos=1)
    with torch.no_grad():
        want = hf(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask)).text_embeds
    graphdef, state = nnx.split(load_checkpoint(tmp_path))
    pooled = jax.jit(lambda s, i, m: api.normalized_embedding(graphdef, s, i, m))
    got = pooled(state, jnp.asarray(ids), jnp.asarray(mask))
    want = want.numpy() / np.linalg.norm(want.numpy(), axis=-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)


def test_full_clip_model_checkpoint_loads_its_text_tower(tmp_path):
    text = dict(
        vocab_size=VOCAB,
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=16,
        pad_token_id=0,
        bos_token_id=3,
        eos_token_id=1,
    )
    vision = dict(
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        image_size=32,
        patch_size=16,
    )
    cfg = transformers.CLIPConfig(text_config=text, vision_config=vision, projection_dim=8)
    torch.manual_seed(0)
    hf = transformers.CLIPModel(cfg).eval()
    hf.save_pretrained(tmp_path)
    ids, mask = _inputs(eos=1)
    with torch.no_grad():
        want = hf.get_text_features(input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask))
    want = getattr(want, "pooler_output", want).numpy()
    ours = load_checkpoint(tmp_path)
    assert isinstance(ours, CLIPTextModelWithProjection)
    assert _rel_err(ours.pool(jnp.asarray(ids), jnp.asarray(mask)), want) < 1e-4
