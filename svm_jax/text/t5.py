"""T5 in Flax NNX, faithful to Hugging Face's ``modeling_t5``.

Attribute names mirror Hugging Face's module tree (``encoder.block.0.layer.0.
SelfAttention.q``), so a flattened ``nnx.State`` path is the checkpoint name
up to the leaf (``kernel``/``embedding`` -> ``weight``; see ``checkpoint.py``).

T5's conventions: relative position buckets (bidirectional in the encoder,
causal in the decoder) computed in the first block of a stack and shared by the
rest; RMS layer norm without mean or bias; no biases; no 1/sqrt(d) attention
scaling; a tied lm_head whose input is scaled by d_model**-0.5.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from svm_jax.config import TextConfig
from svm_jax.text.layers import activation, attention, causal_mask, key_mask, normal


@dataclasses.dataclass(frozen=True)
class T5ModelConfig:
    """The fields of a ``transformers.T5Config`` that decide the computation."""

    vocab_size: int = 32128
    d_model: int = 512
    d_kv: int = 64
    d_ff: int = 2048
    num_layers: int = 6
    num_decoder_layers: int = 6
    num_heads: int = 8
    relative_attention_num_buckets: int = 32
    relative_attention_max_distance: int = 128
    layer_norm_epsilon: float = 1e-6
    feed_forward_proj: str = "relu"
    """relu | gated-gelu | {act} | gated-{act}"""
    tie_word_embeddings: bool = True
    """lm_head shares ``shared``'s weights."""
    scale_decoder_outputs: bool = True
    """Multiply decoder outputs by d_model**-0.5 before the lm_head."""
    pad_token_id: int = 0
    eos_token_id: int = 1
    decoder_start_token_id: int = 0
    dtype: str = "float32"
    """Compute dtype (parameters are float32)."""

    @property
    def is_gated(self) -> bool:
        return self.feed_forward_proj.split("-")[0] == "gated"

    @property
    def act(self) -> str:
        if self.feed_forward_proj == "gated-gelu":
            return "gelu_new"
        return self.feed_forward_proj.split("-")[-1]

    @classmethod
    def from_hf(cls, hf: Mapping[str, Any] | Any, dtype: str = "float32") -> T5ModelConfig:
        """From a ``transformers.T5Config`` or its ``config.json`` dict."""
        d = dict(hf if isinstance(hf, Mapping) else hf.to_dict())
        tie = bool(d.get("tie_word_embeddings", True))
        eos = d.get("eos_token_id", 1)
        return cls(
            vocab_size=d["vocab_size"],
            d_model=d["d_model"],
            d_kv=d["d_kv"],
            d_ff=d["d_ff"],
            num_layers=d["num_layers"],
            num_decoder_layers=d.get("num_decoder_layers") or d["num_layers"],
            num_heads=d["num_heads"],
            relative_attention_num_buckets=d.get("relative_attention_num_buckets", 32),
            relative_attention_max_distance=d.get("relative_attention_max_distance", 128),
            layer_norm_epsilon=d.get("layer_norm_epsilon", 1e-6),
            feed_forward_proj=d.get("feed_forward_proj", "relu"),
            tie_word_embeddings=tie,
            scale_decoder_outputs=bool(d.get("scale_decoder_outputs", tie)),
            pad_token_id=d.get("pad_token_id", 0),
            eos_token_id=eos[0] if isinstance(eos, list) else eos,
            decoder_start_token_id=d.get("decoder_start_token_id", d.get("pad_token_id", 0)),
            dtype=dtype,
        )

    @classmethod
    def from_text_config(cls, cfg: TextConfig) -> T5ModelConfig:
        """The framework's sizes (pad 0, eos 1 as ``tokenizer.train_tokenizer`` assigns)."""
        return cls(
            vocab_size=cfg.vocab_size,
            d_model=cfg.d_model,
            d_kv=cfg.d_kv,
            d_ff=cfg.d_ff,
            num_layers=cfg.num_layers,
            num_decoder_layers=cfg.num_decoder_layers,
            num_heads=cfg.num_heads,
            relative_attention_num_buckets=cfg.relative_buckets,
            relative_attention_max_distance=cfg.relative_max_distance,
            layer_norm_epsilon=cfg.layer_norm_eps,
            feed_forward_proj=cfg.feed_forward,
            dtype=cfg.dtype,
        )

    def to_hf(self, architecture: str) -> dict[str, Any]:
        """A ``config.json`` dict that ``transformers.T5Config`` reads back."""
        d = dataclasses.asdict(self)
        d.pop("dtype")
        d.update(model_type="t5", architectures=[architecture], is_encoder_decoder=True)
        d["dense_act_fn"], d["is_gated_act"] = self.act, self.is_gated
        return d


def relative_position_bucket(
    relative_position: np.ndarray, bidirectional: bool, num_buckets: int, max_distance: int
) -> np.ndarray:
    """T5's bucket of each (memory - query) offset; int32 in [0, num_buckets).

    Exact buckets for small offsets, logarithmic ones up to ``max_distance``.
    Computed on the host in float32 like Hugging Face (shapes are static).
    """
    rel = np.asarray(relative_position, dtype=np.int64)
    buckets = np.zeros_like(rel)
    if bidirectional:
        num_buckets //= 2
        buckets += (rel > 0).astype(np.int64) * num_buckets
        n = np.abs(rel)
    else:
        n = -np.minimum(rel, 0)
    max_exact = num_buckets // 2
    with np.errstate(divide="ignore"):
        ratio = np.log(n.astype(np.float32) / np.float32(max_exact)).astype(np.float32)
    scaled = (
        ratio / np.float32(math.log(max_distance / max_exact)) * np.float32(num_buckets - max_exact)
    )
    large = max_exact + np.where(np.isfinite(scaled), scaled, 0).astype(np.int64)
    large = np.minimum(large, num_buckets - 1)
    return (buckets + np.where(n < max_exact, n, large)).astype(np.int32)


class T5LayerNorm(nnx.Module):
    """RMS norm: x / sqrt(mean(x^2) + eps) * weight; no mean subtraction, no bias."""

    def __init__(self, d: int, eps: float):
        self.weight = nnx.Param(jnp.ones((d,), jnp.float32))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [..., d] -> [..., d] (variance in float32)."""
        var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
        y = (x.astype(jnp.float32) * jax.lax.rsqrt(var + self.eps)).astype(x.dtype)
        return self.weight[...].astype(x.dtype) * y


def _linear(d_in: int, d_out: int, std: float, cfg: T5ModelConfig, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(
        d_in, d_out, use_bias=False, dtype=jnp.dtype(cfg.dtype), kernel_init=normal(std), rngs=rngs
    )


class T5Attention(nnx.Module):
    """Multi-head attention without scaling; optionally owns the relative position bias."""

    def __init__(self, cfg: T5ModelConfig, has_bias: bool, causal: bool, rngs: nnx.Rngs):
        inner, d = cfg.num_heads * cfg.d_kv, cfg.d_model
        self.q = _linear(d, inner, (d * cfg.d_kv) ** -0.5, cfg, rngs)
        self.k = _linear(d, inner, d**-0.5, cfg, rngs)
        self.v = _linear(d, inner, d**-0.5, cfg, rngs)
        self.o = _linear(inner, d, inner**-0.5, cfg, rngs)
        if has_bias:
            self.relative_attention_bias = nnx.Embed(
                cfg.relative_attention_num_buckets,
                cfg.num_heads,
                embedding_init=normal(d**-0.5),
                rngs=rngs,
            )
        self.has_bias, self.causal = has_bias, causal
        self.num_heads, self.d_kv = cfg.num_heads, cfg.d_kv
        self.num_buckets = cfg.relative_attention_num_buckets
        self.max_distance = cfg.relative_attention_max_distance

    def compute_bias(self, q_len: int, k_len: int) -> jax.Array:
        """Relative position bias [1, H, Q, K] (float32)."""
        rel = np.arange(k_len)[None, :] - np.arange(q_len)[:, None]
        buckets = relative_position_bucket(
            rel, not self.causal, self.num_buckets, self.max_distance
        )
        values = self.relative_attention_bias.embedding[...][jnp.asarray(buckets)]
        return jnp.transpose(values, (2, 0, 1))[None].astype(jnp.float32)

    def __call__(
        self,
        x: jax.Array,
        mask: jax.Array | None,
        kv: jax.Array | None = None,
        position_bias: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """x: [N, Q, d]; kv: [N, K, d] (None = self-attention); mask bool ~[N, H, Q, K].

        Returns (out [N, Q, d], position_bias [1, H, Q, K]) so later blocks reuse the bias.
        """
        kv = x if kv is None else kv
        split = lambda t: t.reshape(*t.shape[:-1], self.num_heads, self.d_kv)
        q, k, v = split(self.q(x)), split(self.k(kv)), split(self.v(kv))
        if position_bias is None:
            shape = (1, self.num_heads, x.shape[1], kv.shape[1])
            has = self.has_bias
            position_bias = self.compute_bias(*shape[2:]) if has else jnp.zeros(shape, jnp.float32)
        out = attention(q, k, v, mask, position_bias, scale=1.0)
        return self.o(out.reshape(*out.shape[:-2], -1)), position_bias


class T5LayerSelfAttention(nnx.Module):
    def __init__(self, cfg: T5ModelConfig, has_bias: bool, causal: bool, rngs: nnx.Rngs):
        self.SelfAttention = T5Attention(cfg, has_bias, causal, rngs)
        self.layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)

    def __call__(self, x, mask, position_bias=None):
        out, position_bias = self.SelfAttention(self.layer_norm(x), mask, None, position_bias)
        return x + out, position_bias


class T5LayerCrossAttention(nnx.Module):
    def __init__(self, cfg: T5ModelConfig, rngs: nnx.Rngs):
        self.EncDecAttention = T5Attention(cfg, False, False, rngs)
        self.layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)

    def __call__(self, x, kv, mask, position_bias=None):
        out, position_bias = self.EncDecAttention(self.layer_norm(x), mask, kv, position_bias)
        return x + out, position_bias


class T5DenseActDense(nnx.Module):
    """wo(act(wi x))."""

    def __init__(self, cfg: T5ModelConfig, rngs: nnx.Rngs):
        self.wi = _linear(cfg.d_model, cfg.d_ff, cfg.d_model**-0.5, cfg, rngs)
        self.wo = _linear(cfg.d_ff, cfg.d_model, cfg.d_ff**-0.5, cfg, rngs)
        self.act = activation(cfg.act)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.wo(self.act(self.wi(x)))


class T5DenseGatedActDense(nnx.Module):
    """wo(act(wi_0 x) * wi_1 x) (T5 v1.1's gated-gelu with gelu_new)."""

    def __init__(self, cfg: T5ModelConfig, rngs: nnx.Rngs):
        self.wi_0 = _linear(cfg.d_model, cfg.d_ff, cfg.d_model**-0.5, cfg, rngs)
        self.wi_1 = _linear(cfg.d_model, cfg.d_ff, cfg.d_model**-0.5, cfg, rngs)
        self.wo = _linear(cfg.d_ff, cfg.d_model, cfg.d_ff**-0.5, cfg, rngs)
        self.act = activation(cfg.act)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.wo(self.act(self.wi_0(x)) * self.wi_1(x))


class T5LayerFF(nnx.Module):
    def __init__(self, cfg: T5ModelConfig, rngs: nnx.Rngs):
        ff = T5DenseGatedActDense if cfg.is_gated else T5DenseActDense
        self.DenseReluDense = ff(cfg, rngs)
        self.layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)

    def __call__(self, x: jax.Array) -> jax.Array:
        return x + self.DenseReluDense(self.layer_norm(x))


class T5Block(nnx.Module):
    """Self-attention, (decoder only) cross-attention, feed-forward; each pre-norm residual."""

    def __init__(self, cfg: T5ModelConfig, has_bias: bool, is_decoder: bool, rngs: nnx.Rngs):
        layers = [T5LayerSelfAttention(cfg, has_bias, is_decoder, rngs)]
        if is_decoder:
            layers.append(T5LayerCrossAttention(cfg, rngs))
        layers.append(T5LayerFF(cfg, rngs))
        self.layer = nnx.List(layers)
        self.is_decoder = is_decoder

    def __call__(self, x, mask, bias, enc=None, enc_mask=None, enc_bias=None):
        x, bias = self.layer[0](x, mask, bias)
        if self.is_decoder:
            x, enc_bias = self.layer[1](x, enc, enc_mask, enc_bias)
        return self.layer[-1](x), bias, enc_bias


class T5Stack(nnx.Module):
    """The encoder (bidirectional) or decoder (causal + cross-attention) stack.

    Takes embeddings, not ids: the token embedding is the model's ``shared``.
    """

    def __init__(self, cfg: T5ModelConfig, is_decoder: bool, *, rngs: nnx.Rngs):
        n = cfg.num_decoder_layers if is_decoder else cfg.num_layers
        self.block = nnx.List([T5Block(cfg, i == 0, is_decoder, rngs) for i in range(n)])
        self.final_layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)
        self.is_decoder = is_decoder

    def __call__(
        self,
        x: jax.Array,
        mask: jax.Array | None = None,
        enc: jax.Array | None = None,
        enc_mask: jax.Array | None = None,
    ) -> jax.Array:
        """x: [N, L, d]; mask: [N, L] 0/1 or None; enc: [N, S, d]; enc_mask: [N, S].

        Returns hidden states [N, L, d] after the final layer norm.
        """
        self_mask = key_mask(mask)
        if self.is_decoder:
            causal = causal_mask(x.shape[1])
            self_mask = causal if self_mask is None else self_mask & causal
        cross_mask = key_mask(enc_mask)
        bias = enc_bias = None
        for block in self.block:
            x, bias, enc_bias = block(x, self_mask, bias, enc, cross_mask, enc_bias)
        return self.final_layer_norm(x)


def _shared(cfg: T5ModelConfig, rngs: nnx.Rngs) -> nnx.Embed:
    return nnx.Embed(
        cfg.vocab_size,
        cfg.d_model,
        dtype=jnp.dtype(cfg.dtype),
        embedding_init=normal(1.0),
        rngs=rngs,
    )


class T5EncoderModel(nnx.Module):
    """``transformers.T5EncoderModel``: token ids -> contextual token embeddings."""

    hf_architecture = "T5EncoderModel"

    def __init__(self, cfg: T5ModelConfig, *, rngs: nnx.Rngs):
        self.config = cfg
        self.shared = _shared(cfg, rngs)
        self.encoder = T5Stack(cfg, False, rngs=rngs)

    def __call__(self, ids: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """ids, mask: [N, L] -> hidden states [N, L, d_model]."""
        return self.encoder(self.shared(ids), mask)

    encode = __call__

    def pool(self, ids: jax.Array, mask: jax.Array) -> jax.Array:
        """Masked mean of the token states: [N, d_model]."""
        return masked_mean(self.encode(ids, mask), mask)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """x: [N, L, d], mask: [N, L] -> [N, d] mean over real tokens (float32)."""
    w = mask.astype(jnp.float32)[..., None]
    return jnp.sum(x.astype(jnp.float32) * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)


class T5ForConditionalGeneration(nnx.Module):
    """``transformers.T5ForConditionalGeneration``: encoder, decoder and lm_head."""

    hf_architecture = "T5ForConditionalGeneration"

    def __init__(self, cfg: T5ModelConfig, *, rngs: nnx.Rngs):
        self.config = cfg
        self.shared = _shared(cfg, rngs)
        self.encoder = T5Stack(cfg, False, rngs=rngs)
        self.decoder = T5Stack(cfg, True, rngs=rngs)
        if not cfg.tie_word_embeddings:
            self.lm_head = _linear(cfg.d_model, cfg.vocab_size, 1.0, cfg, rngs)

    def encode(self, ids: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """ids, mask: [N, S] -> encoder states [N, S, d_model]."""
        return self.encoder(self.shared(ids), mask)

    def pool(self, ids: jax.Array, mask: jax.Array) -> jax.Array:
        """Masked mean of the encoder states: [N, d_model]."""
        return masked_mean(self.encode(ids, mask), mask)

    def decoder_states(
        self,
        x: jax.Array,
        enc: jax.Array,
        enc_mask: jax.Array | None = None,
        dec_mask: jax.Array | None = None,
    ) -> jax.Array:
        """Decoder input embeddings x [N, T, d_model] -> final states [N, T, d_model] (scaled
        as the lm_head reads them), for decoders whose inputs are not all vocabulary ids."""
        h = self.decoder(x, dec_mask, enc, enc_mask)
        if self.config.scale_decoder_outputs:
            h = h * (self.config.d_model**-0.5)
        return h

    def lm_logits(self, h: jax.Array) -> jax.Array:
        """``decoder_states`` [N, T, d_model] -> logits [N, T, vocab] (float32)."""
        if self.config.tie_word_embeddings:
            logits = jnp.einsum("ntd,vd->ntv", h, self.shared.embedding[...].astype(h.dtype))
        else:
            logits = self.lm_head(h)
        return logits.astype(jnp.float32)

    def decode(
        self,
        dec_ids: jax.Array,
        enc: jax.Array,
        enc_mask: jax.Array | None = None,
        dec_mask: jax.Array | None = None,
    ) -> jax.Array:
        """dec_ids: [N, T]; enc: [N, S, d_model]; masks 0/1 -> logits [N, T, vocab] (float32).

        ``enc`` may come from any encoder of width d_model (the trajectory summarizer's).
        """
        return self.lm_logits(self.decoder_states(self.shared(dec_ids), enc, enc_mask, dec_mask))

    def __call__(
        self,
        ids: jax.Array,
        mask: jax.Array | None,
        dec_ids: jax.Array,
        dec_mask: jax.Array | None = None,
    ) -> jax.Array:
        """Teacher-forced logits [N, T, vocab] for decoder inputs dec_ids [N, T]."""
        return self.decode(dec_ids, self.encode(ids, mask), mask, dec_mask)


def greedy_decode(
    model: T5ForConditionalGeneration,
    enc: jax.Array,
    enc_mask: jax.Array | None,
    max_new_tokens: int,
) -> jax.Array:
    """Greedy decoding into a fixed-length buffer; jittable (``lax.fori_loop``).

    Each step recomputes the decoder over the whole buffer (causal, so later
    slots do not affect earlier ones). After a row emits eos it emits pad, as
    ``transformers``' ``generate`` does.

    Args:
      model: the seq2seq model (its decoder and lm_head are used).
      enc: [N, S, d_model] encoder states; enc_mask: [N, S] 0/1.
      max_new_tokens: T, tokens generated per row.

    Returns:
      int32 [N, T + 1]: decoder_start_token_id, then the generated tokens.
    """
    cfg = model.config
    return greedy(
        lambda buf: model.decode(buf, enc, enc_mask),
        enc.shape[0],
        max_new_tokens,
        cfg.decoder_start_token_id,
        cfg.pad_token_id,
        cfg.eos_token_id,
    )


def greedy(
    logits_fn: Any, n: int, max_new_tokens: int, start_id: int, pad_id: int, eos_id: int
) -> jax.Array:
    """``greedy_decode``'s loop for any decoder: logits_fn(buf [N, T] int32) -> logits
    [N, T, V] (causal); returns int32 [N, T + 1], start_id then the argmax tokens, pad_id
    after a row's eos_id."""
    buf = jnp.full((n, max_new_tokens + 1), pad_id, jnp.int32)
    buf = buf.at[:, 0].set(start_id)

    def step(t, carry):
        buf, done = carry
        logits = logits_fn(buf[:, :-1])
        last = jax.lax.dynamic_index_in_dim(logits, t, axis=1, keepdims=False)
        nxt = jnp.where(done, pad_id, jnp.argmax(last, axis=-1).astype(jnp.int32))
        buf = jax.lax.dynamic_update_index_in_dim(buf, nxt[:, None], t + 1, axis=1)
        return buf, done | (nxt == eos_id)

    buf, _ = jax.lax.fori_loop(0, max_new_tokens, step, (buf, jnp.zeros((n,), bool)))
    return buf
