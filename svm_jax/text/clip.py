"""CLIP's text transformer in Flax NNX, faithful to ``transformers``' ``modeling_clip``.

Attribute names mirror ``CLIPTextModelWithProjection`` (``text_model.encoder.
layers.0.self_attn.q_proj``) so state paths are checkpoint names (see
``checkpoint.py``). Causal self-attention, learned positions, pre-LN blocks
with biases, a final layer norm, pooling at the end token, and a bias-free
text projection: the embedding CLIPScore compares.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.config import TextConfig
from svm_jax.text.layers import activation, attention, causal_mask, key_mask, layer_norm, normal


@dataclasses.dataclass(frozen=True)
class ClipTextModelConfig:
    """The fields of a ``transformers.CLIPTextConfig`` that decide the computation."""

    vocab_size: int = 49408
    hidden_size: int = 512
    intermediate_size: int = 2048
    projection_dim: int = 512
    num_hidden_layers: int = 12
    num_attention_heads: int = 8
    max_position_embeddings: int = 77
    hidden_act: str = "quick_gelu"
    layer_norm_eps: float = 1e-5
    pad_token_id: int = 1
    bos_token_id: int = 49406
    eos_token_id: int = 49407
    """Pooling position: the first eos (or, for the legacy value 2, the largest id)."""
    dtype: str = "float32"

    @classmethod
    def from_hf(cls, hf: Mapping[str, Any] | Any, dtype: str = "float32") -> ClipTextModelConfig:
        """From a ``CLIPTextConfig`` / ``CLIPConfig`` or its ``config.json`` dict."""
        d = dict(hf if isinstance(hf, Mapping) else hf.to_dict())
        if "text_config" in d:  # a full CLIPModel: the text tower plus the shared projection
            d = {**d["text_config"], "projection_dim": d.get("projection_dim", 512)}
        names = [f.name for f in dataclasses.fields(cls) if f.name != "dtype"]
        return cls(**{k: d[k] for k in names if k in d}, dtype=dtype)

    @classmethod
    def from_text_config(cls, cfg: TextConfig) -> ClipTextModelConfig:
        """The framework's sizes; special ids as ``tokenizer.train_tokenizer`` assigns them."""
        return cls(
            vocab_size=cfg.vocab_size,
            hidden_size=cfg.d_model,
            intermediate_size=cfg.d_ff,
            projection_dim=cfg.projection_dim,
            num_hidden_layers=cfg.num_layers,
            num_attention_heads=cfg.num_heads,
            max_position_embeddings=cfg.max_len,
            hidden_act=cfg.clip_act,
            pad_token_id=0,
            bos_token_id=3,
            eos_token_id=1,
            dtype=cfg.dtype,
        )

    def to_hf(self, architecture: str) -> dict[str, Any]:
        """A ``config.json`` dict that ``transformers.CLIPTextConfig`` reads back."""
        d = dataclasses.asdict(self)
        d.pop("dtype")
        d.update(model_type="clip_text_model", architectures=[architecture])
        return d


def _linear(d_in: int, d_out: int, std: float, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
    return nnx.Linear(d_in, d_out, dtype=jnp.dtype(cfg.dtype), kernel_init=normal(std), rngs=rngs)


def _layer_norm(cfg: ClipTextModelConfig, rngs: nnx.Rngs) -> nnx.LayerNorm:
    return layer_norm(cfg.hidden_size, cfg.layer_norm_eps, cfg.dtype, rngs)


class CLIPTextEmbeddings(nnx.Module):
    def __init__(self, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
        dt = jnp.dtype(cfg.dtype)
        self.token_embedding = nnx.Embed(
            cfg.vocab_size, cfg.hidden_size, dtype=dt, embedding_init=normal(0.02), rngs=rngs
        )
        self.position_embedding = nnx.Embed(
            cfg.max_position_embeddings,
            cfg.hidden_size,
            dtype=dt,
            embedding_init=normal(0.01),
            rngs=rngs,
        )

    def __call__(self, ids: jax.Array) -> jax.Array:
        """ids: [N, L] (L <= max_position_embeddings) -> [N, L, hidden]."""
        max_len = self.position_embedding.num_embeddings
        if ids.shape[1] > max_len:
            raise ValueError(f"{ids.shape[1]} tokens exceed max_position_embeddings={max_len}")
        return self.token_embedding(ids) + self.position_embedding(jnp.arange(ids.shape[1]))[None]


class CLIPAttention(nnx.Module):
    """Multi-head attention with biases, scaled by head_dim**-0.5."""

    def __init__(self, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
        d, layers = cfg.hidden_size, cfg.num_hidden_layers
        in_std = d**-0.5 * (2 * layers) ** -0.5
        self.q_proj = _linear(d, d, in_std, cfg, rngs)
        self.k_proj = _linear(d, d, in_std, cfg, rngs)
        self.v_proj = _linear(d, d, in_std, cfg, rngs)
        self.out_proj = _linear(d, d, d**-0.5, cfg, rngs)
        self.num_heads = cfg.num_attention_heads
        self.head_dim = d // cfg.num_attention_heads

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """x: [N, L, d]; mask bool ~[N, H, L, L] -> [N, L, d]."""
        split = lambda t: t.reshape(*t.shape[:-1], self.num_heads, self.head_dim)
        q, k, v = split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x))
        out = attention(q, k, v, mask, scale=self.head_dim**-0.5)
        return self.out_proj(out.reshape(*out.shape[:-2], -1))


class CLIPMLP(nnx.Module):
    def __init__(self, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
        d, layers = cfg.hidden_size, cfg.num_hidden_layers
        self.fc1 = _linear(d, cfg.intermediate_size, (2 * d) ** -0.5, cfg, rngs)
        self.fc2 = _linear(cfg.intermediate_size, d, d**-0.5 * (2 * layers) ** -0.5, cfg, rngs)
        self.act = activation(cfg.hidden_act)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(self.act(self.fc1(x)))


class CLIPEncoderLayer(nnx.Module):
    """x + attn(ln1 x), then x + mlp(ln2 x)."""

    def __init__(self, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
        self.self_attn = CLIPAttention(cfg, rngs)
        self.layer_norm1 = _layer_norm(cfg, rngs)
        self.mlp = CLIPMLP(cfg, rngs)
        self.layer_norm2 = _layer_norm(cfg, rngs)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        x = x + self.self_attn(self.layer_norm1(x), mask)
        return x + self.mlp(self.layer_norm2(x))


class CLIPEncoder(nnx.Module):
    def __init__(self, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
        self.layers = nnx.List([CLIPEncoderLayer(cfg, rngs) for _ in range(cfg.num_hidden_layers)])

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        for layer in self.layers:
            x = layer(x, mask)
        return x


def end_token_index(ids: jax.Array, eos_token_id: int) -> jax.Array:
    """int32 [N]: where CLIP pools each row of ids [N, L].

    The first ``eos_token_id``; for the legacy config value 2, the largest id
    (OpenAI's end-of-text token is the top of its vocabulary), as transformers does.
    """
    if eos_token_id == 2:
        return jnp.argmax(ids, axis=-1).astype(jnp.int32)
    return jnp.argmax((ids == eos_token_id).astype(jnp.int32), axis=-1).astype(jnp.int32)


class CLIPTextTransformer(nnx.Module):
    """``transformers.CLIPTextModel``'s body: states and the pooled end-token state."""

    def __init__(self, cfg: ClipTextModelConfig, rngs: nnx.Rngs):
        self.embeddings = CLIPTextEmbeddings(cfg, rngs)
        self.encoder = CLIPEncoder(cfg, rngs)
        self.final_layer_norm = _layer_norm(cfg, rngs)
        self.eos_token_id = cfg.eos_token_id

    def __call__(self, ids: jax.Array, mask: jax.Array | None = None):
        """ids, mask: [N, L] -> (states [N, L, d], pooled [N, d])."""
        attn_mask = causal_mask(ids.shape[1])
        if mask is not None:
            attn_mask = attn_mask & key_mask(mask)
        h = self.final_layer_norm(self.encoder(self.embeddings(ids), attn_mask))
        idx = end_token_index(ids, self.eos_token_id)
        return h, jnp.take_along_axis(h, idx[:, None, None], axis=1)[:, 0]


class CLIPTextModelWithProjection(nnx.Module):
    """``transformers.CLIPTextModelWithProjection``: ids -> states and text_embeds."""

    hf_architecture = "CLIPTextModelWithProjection"

    def __init__(self, cfg: ClipTextModelConfig, *, rngs: nnx.Rngs):
        self.config = cfg
        self.text_model = CLIPTextTransformer(cfg, rngs)
        self.text_projection = nnx.Linear(
            cfg.hidden_size,
            cfg.projection_dim,
            use_bias=False,
            dtype=jnp.dtype(cfg.dtype),
            kernel_init=normal(cfg.hidden_size**-0.5),
            rngs=rngs,
        )

    def __call__(self, ids: jax.Array, mask: jax.Array | None = None):
        """ids, mask: [N, L] -> (states [N, L, hidden], text_embeds [N, projection_dim])."""
        h, pooled = self.text_model(ids, mask)
        return h, self.text_projection(pooled)

    def encode(self, ids: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """Token states [N, L, hidden] (after the final layer norm)."""
        return self.text_model(ids, mask)[0]

    def pool(self, ids: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """text_embeds [N, projection_dim] (unnormalised, as transformers returns them)."""
        return self(ids, mask)[1]
