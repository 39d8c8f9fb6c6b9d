"""Checkpoint I/O: strict loading with named mismatches, and save -> reload in HF format."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import load_file, save_file

from svm_jax.config import TextConfig
from svm_jax.text import api
from svm_jax.text.checkpoint import (
    expected_shapes,
    hf_state_dict,
    load_checkpoint,
    load_weights,
    save_checkpoint,
)
from svm_jax.text.t5 import T5ForConditionalGeneration, T5ModelConfig

CFG = TextConfig(vocab_size=50, d_model=32, d_kv=8, d_ff=48, num_heads=4, max_len=10)


def _ids():
    ids = np.random.default_rng(0).integers(4, 50, (2, 10)).astype(np.int32)
    ids[:, -1] = 1
    return jnp.asarray(ids), jnp.ones((2, 10), jnp.int32)


@pytest.mark.parametrize("kind", ["t5", "clip"])
def test_saved_encoder_reloads_to_identical_outputs(tmp_path, kind):
    model = api.build_encoder(CFG, kind, rngs=nnx.Rngs(1))
    save_checkpoint(model, tmp_path)
    again = load_checkpoint(tmp_path)
    assert type(again) is type(model) and again.config == model.config
    ids, mask = _ids()
    np.testing.assert_array_equal(np.asarray(model.pool(ids, mask)), again.pool(ids, mask))


def test_build_encoder_loads_the_configured_checkpoint_dir(tmp_path):
    model = api.build_encoder(CFG, "t5", rngs=nnx.Rngs(1))
    save_checkpoint(model, tmp_path)
    loaded = api.build_encoder(
        TextConfig(encoder="t5", t5_dir=str(tmp_path)), rngs=nnx.Rngs(5)
    )  # sizes come from config.json, not from TextConfig
    ids, mask = _ids()
    np.testing.assert_array_equal(np.asarray(model.encode(ids, mask)), loaded.encode(ids, mask))


def test_untied_lm_head_round_trips(tmp_path):
    cfg = T5ModelConfig.from_text_config(CFG)
    cfg = type(cfg)(**{**cfg.__dict__, "tie_word_embeddings": False})
    model = T5ForConditionalGeneration(cfg, rngs=nnx.Rngs(2))
    assert "lm_head.weight" in expected_shapes(model)
    save_checkpoint(model, tmp_path)
    again = load_checkpoint(tmp_path)
    ids, mask = _ids()
    np.testing.assert_array_equal(np.asarray(model(ids, mask, ids)), again(ids, mask, ids))


def _write_t5(tmp_path):
    model = api.build_encoder(CFG, "t5", rngs=nnx.Rngs(1))
    save_checkpoint(model, tmp_path)
    return model, tmp_path / "model.safetensors"


def test_shape_mismatch_names_parameter_shapes_and_path(tmp_path):
    model, file = _write_t5(tmp_path)
    weights = load_file(file)
    name = "encoder.block.1.layer.1.DenseReluDense.wi.weight"
    weights[name] = np.zeros((40, 32), np.float32)
    save_file(weights, file)
    with pytest.raises(ValueError) as err:
        load_weights(model, tmp_path)
    msg = str(err.value)
    assert name in msg and "(48, 32)" in msg and "(40, 32)" in msg and str(tmp_path) in msg


def test_missing_parameter_is_the_first_mismatch_named(tmp_path):
    model, file = _write_t5(tmp_path)
    weights = load_file(file)
    del weights["encoder.block.0.layer.0.SelfAttention.k.weight"]
    del weights["encoder.final_layer_norm.weight"]
    save_file(weights, file)
    with pytest.raises(ValueError, match=r"SelfAttention\.k\.weight.*missing"):
        load_checkpoint(tmp_path)


def test_unexpected_parameter_is_rejected(tmp_path):
    _, file = _write_t5(tmp_path)
    weights = load_file(file)
    weights["encoder.block.0.layer.0.SelfAttention.extra.weight"] = np.zeros((2,), np.float32)
    save_file(weights, file)
    with pytest.raises(ValueError, match=r"unexpected parameter .*extra\.weight"):
        load_checkpoint(tmp_path)


def test_config_with_other_sizes_is_rejected(tmp_path):
    _write_t5(tmp_path)
    cfg_file = tmp_path / "config.json"
    hf = json.loads(cfg_file.read_text())
    cfg_file.write_text(json.dumps({**hf, "d_ff": 64}))
    with pytest.raises(ValueError, match=r"expected shape \(64, 32\), found shape \(48, 32\)"):
        load_checkpoint(tmp_path)


def test_missing_directory_and_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_checkpoint(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_checkpoint(tmp_path)
    _write_t5(tmp_path / "ck")
    (tmp_path / "ck" / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        load_checkpoint(tmp_path / "ck")


def test_saved_checkpoints_load_in_transformers(tmp_path):
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    ids, mask = _ids()
    t5 = api.build_seq2seq(CFG, rngs=nnx.Rngs(3))
    clip = api.build_encoder(CFG, "clip", rngs=nnx.Rngs(4))
    save_checkpoint(t5, tmp_path / "t5")
    save_checkpoint(clip, tmp_path / "clip")
    hf_t5 = transformers.T5ForConditionalGeneration.from_pretrained(tmp_path / "t5").eval()
    hf_clip = transformers.CLIPTextModelWithProjection.from_pretrained(tmp_path / "clip").eval()
    ti, tm = torch.tensor(np.asarray(ids)).long(), torch.tensor(np.asarray(mask)).long()
    with torch.no_grad():
        logits = hf_t5(input_ids=ti, attention_mask=tm, decoder_input_ids=ti).logits.numpy()
        embeds = hf_clip(input_ids=ti, attention_mask=tm).text_embeds.numpy()
    np.testing.assert_allclose(np.asarray(t5(ids, mask, ids)), logits, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(clip.pool(ids, mask)), embeds, rtol=1e-4, atol=1e-5)


def test_hf_state_dict_uses_pytorch_layout():
    model = api.build_encoder(CFG, "clip", rngs=nnx.Rngs(0))
    sd = hf_state_dict(model)
    assert sd["text_model.encoder.layers.0.mlp.fc1.weight"].shape == (48, 32)
    assert sd["text_projection.weight"].shape == (64, 32)
    assert sd["text_model.embeddings.position_embedding.weight"].shape == (10, 32)
    kernel = model.text_model.encoder.layers[0].mlp.fc1.kernel[...]
    np.testing.assert_array_equal(sd["text_model.encoder.layers.0.mlp.fc1.weight"], kernel.T)
    assert jax.tree.all(jax.tree.map(lambda x: x.dtype == jnp.float32, nnx.state(model)))


@pytest.mark.parametrize("kind", ["t5", "clip"])
def test_bfloat16_compute_keeps_float32_params_and_finite_outputs(kind):
    model = api.build_encoder(TextConfig(dtype="bfloat16"), kind, rngs=nnx.Rngs(0))
    ids = jnp.ones((2, 48), jnp.int32)
    tokens = model.encode(ids, jnp.ones_like(ids))
    assert tokens.dtype == jnp.bfloat16 and bool(jnp.isfinite(tokens.astype(jnp.float32)).all())
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


def test_modules_build_from_a_transformers_config_object():
    transformers = pytest.importorskip("transformers")
    hf = transformers.T5Config(
        vocab_size=50, d_model=32, d_kv=8, d_ff=48, num_layers=1, num_heads=4,
        feed_forward_proj="gated-gelu",
    )  # fmt: skip
    cfg = T5ModelConfig.from_hf(hf)
    assert (cfg.is_gated, cfg.act, cfg.num_decoder_layers) == (True, "gelu_new", 1)
    model = T5ForConditionalGeneration(cfg, rngs=nnx.Rngs(0))
    assert "decoder.block.0.layer.2.DenseReluDense.wi_1.weight" in expected_shapes(model)
