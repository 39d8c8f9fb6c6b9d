"""BERT's encoder in Flax NNX, faithful to ``transformers``' ``modeling_bert``.

Attribute names mirror ``transformers.BertModel`` (``encoder.layer.0.attention.
self.query``, ``embeddings.LayerNorm``) so state paths are checkpoint names (see
``checkpoint.py``). Word + learned absolute position + token-type embeddings
and a layer norm; post-LN blocks (x = LN(x + attn(x)), x = LN(x + mlp(x))) with
biases, exact (erf) GELU, bidirectional attention over the unmasked keys; the
``tanh`` pooler head on the first token.

Sentence embeddings are sentence-transformers' ``Pooling`` (mean over the real
tokens) and, for all-MiniLM-L6-v2, its ``Normalize`` (unit L2 norm): ``pool``
and ``sentence_embedding``. The pooler head is kept because the checkpoints
carry it (its output is the second value of ``__call__``); no sentence
embedding uses it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.text.layers import activation, attention, key_mask, layer_norm, normal
from svm_jax.text.t5 import masked_mean


@dataclasses.dataclass(frozen=True)
class BertModelConfig:
    """The fields of a ``transformers.BertConfig`` that decide the computation.

    Defaults are ``BertConfig``'s (BERT-base); all-MiniLM-L6-v2's ``config.json``
    gives hidden 384, 6 layers, 12 heads, intermediate 1536.
    """

    vocab_size: int = 30522
    hidden_size: int = 768
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    hidden_act: str = "gelu"
    """``gelu`` is the exact (erf) GELU, as in ``transformers``' ``ACT2FN``."""
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    initializer_range: float = 0.02
    layer_norm_eps: float = 1e-12
    pad_token_id: int = 0
    dtype: str = "float32"
    """Compute dtype (parameters are float32)."""

    @classmethod
    def from_hf(cls, hf: Mapping[str, Any] | Any, dtype: str = "float32") -> BertModelConfig:
        """From a ``transformers.BertConfig`` or its ``config.json`` dict.

        Raises ValueError for relative position embeddings (only ``absolute`` is ported).
        """
        d = dict(hf if isinstance(hf, Mapping) else hf.to_dict())
        kind = d.get("position_embedding_type", "absolute")
        if kind != "absolute":
            raise ValueError(f"position_embedding_type {kind!r} is not supported (only 'absolute')")
        names = [f.name for f in dataclasses.fields(cls) if f.name != "dtype"]
        return cls(**{k: d[k] for k in names if k in d}, dtype=dtype)

    def to_hf(self, architecture: str) -> dict[str, Any]:
        """A ``config.json`` dict that ``transformers.BertConfig`` reads back."""
        d = dataclasses.asdict(self)
        d.pop("dtype")
        d.update(
            model_type="bert", architectures=[architecture], position_embedding_type="absolute"
        )
        return d


def _linear(d_in: int, d_out: int, cfg: BertModelConfig, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(
        d_in,
        d_out,
        dtype=jnp.dtype(cfg.dtype),
        kernel_init=normal(cfg.initializer_range),
        rngs=rngs,
    )


def _layer_norm(cfg: BertModelConfig, rngs: nnx.Rngs) -> nnx.LayerNorm:
    return layer_norm(cfg.hidden_size, cfg.layer_norm_eps, cfg.dtype, rngs)


def _embed(n: int, cfg: BertModelConfig, rngs: nnx.Rngs) -> nnx.Embed:
    return nnx.Embed(
        n,
        cfg.hidden_size,
        dtype=jnp.dtype(cfg.dtype),
        embedding_init=normal(cfg.initializer_range),
        rngs=rngs,
    )


class BertEmbeddings(nnx.Module):
    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.word_embeddings = _embed(cfg.vocab_size, cfg, rngs)
        self.position_embeddings = _embed(cfg.max_position_embeddings, cfg, rngs)
        self.token_type_embeddings = _embed(cfg.type_vocab_size, cfg, rngs)
        self.LayerNorm = _layer_norm(cfg, rngs)

    def __call__(self, ids: jax.Array, token_type_ids: jax.Array | None = None) -> jax.Array:
        """ids, token_type_ids (None = 0): [N, L] (L <= max_position_embeddings) -> [N, L, d]."""
        max_len = self.position_embeddings.num_embeddings
        if ids.shape[1] > max_len:
            raise ValueError(f"{ids.shape[1]} tokens exceed max_position_embeddings={max_len}")
        if token_type_ids is None:
            token_type_ids = jnp.zeros_like(ids)
        x = self.word_embeddings(ids) + self.token_type_embeddings(token_type_ids)
        x = x + self.position_embeddings(jnp.arange(ids.shape[1]))[None]
        return self.LayerNorm(x)


class BertSelfAttention(nnx.Module):
    """Multi-head attention projections and scores, scaled by head_dim**-0.5."""

    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        d = cfg.hidden_size
        if d % cfg.num_attention_heads:
            raise ValueError(f"hidden_size {d} is not a multiple of {cfg.num_attention_heads}")
        self.query = _linear(d, d, cfg, rngs)
        self.key = _linear(d, d, cfg, rngs)
        self.value = _linear(d, d, cfg, rngs)
        self.num_heads = cfg.num_attention_heads
        self.head_dim = d // cfg.num_attention_heads

    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        """x: [N, L, d]; mask bool ~[N, H, L, L] or None -> context [N, L, d]."""
        split = lambda t: t.reshape(*t.shape[:-1], self.num_heads, self.head_dim)
        q, k, v = split(self.query(x)), split(self.key(x)), split(self.value(x))
        out = attention(q, k, v, mask, scale=self.head_dim**-0.5)
        return out.reshape(*out.shape[:-2], -1)


class BertResidualOutput(nnx.Module):
    """LN(x + dense(h)): ``BertSelfOutput`` and ``BertOutput``, which differ only in d_in."""

    def __init__(self, d_in: int, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.dense = _linear(d_in, cfg.hidden_size, cfg, rngs)
        self.LayerNorm = _layer_norm(cfg, rngs)

    def __call__(self, h: jax.Array, x: jax.Array) -> jax.Array:
        """h: [N, L, d_in], x: [N, L, d] (the block's input) -> [N, L, d]."""
        return self.LayerNorm(self.dense(h) + x)


class BertAttention(nnx.Module):
    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.self = BertSelfAttention(cfg, rngs)  # the checkpoint calls it "self"
        self.output = BertResidualOutput(cfg.hidden_size, cfg, rngs)

    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        return self.output(self.self(x, mask), x)


class BertIntermediate(nnx.Module):
    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.dense = _linear(cfg.hidden_size, cfg.intermediate_size, cfg, rngs)
        self.act = activation(cfg.hidden_act)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.act(self.dense(x))


class BertLayer(nnx.Module):
    """x = LN(x + attn(x)), then LN(x + dense(act(dense(x)))) (post-LN)."""

    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.attention = BertAttention(cfg, rngs)
        self.intermediate = BertIntermediate(cfg, rngs)
        self.output = BertResidualOutput(cfg.intermediate_size, cfg, rngs)

    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        x = self.attention(x, mask)
        return self.output(self.intermediate(x), x)


class BertEncoder(nnx.Module):
    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.layer = nnx.List([BertLayer(cfg, rngs) for _ in range(cfg.num_hidden_layers)])

    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        for layer in self.layer:
            x = layer(x, mask)
        return x


class BertPooler(nnx.Module):
    """tanh(dense(first token's state)): BERT's next-sentence head input."""

    def __init__(self, cfg: BertModelConfig, rngs: nnx.Rngs):
        self.dense = _linear(cfg.hidden_size, cfg.hidden_size, cfg, rngs)

    def __call__(self, h: jax.Array) -> jax.Array:
        """h: [N, L, d] -> [N, d]."""
        return jnp.tanh(self.dense(h[:, 0]))


def l2_normalize(x: jax.Array, eps: float = 1e-12) -> jax.Array:
    """x / max(||x||_2, eps) over the last axis (``torch.nn.functional.normalize``)."""
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), eps)


class BertModel(nnx.Module):
    """``transformers.BertModel``: ids -> token states and the pooler output.

    Shapes: ids, mask, token_type_ids [N, L]; states [N, L, hidden_size].
    """

    hf_architecture = "BertModel"

    def __init__(self, cfg: BertModelConfig, *, rngs: nnx.Rngs):
        self.config = cfg
        self.embeddings = BertEmbeddings(cfg, rngs)
        self.encoder = BertEncoder(cfg, rngs)
        self.pooler = BertPooler(cfg, rngs)

    def __call__(
        self,
        ids: jax.Array,
        mask: jax.Array | None = None,
        token_type_ids: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """ids, mask (1 = real token, None = all), token_type_ids (None = 0): [N, L]
        -> (last_hidden_state [N, L, d], pooler_output [N, d]) as transformers returns them."""
        h = self.encode(ids, mask, token_type_ids)
        return h, self.pooler(h)

    def encode(
        self,
        ids: jax.Array,
        mask: jax.Array | None = None,
        token_type_ids: jax.Array | None = None,
    ) -> jax.Array:
        """Token states [N, L, hidden_size] (after the last block's layer norm)."""
        return self.encoder(self.embeddings(ids, token_type_ids), key_mask(mask))

    def pool(self, ids: jax.Array, mask: jax.Array) -> jax.Array:
        """Mean of the real tokens' states (sentence-transformers' mean ``Pooling``):
        [N, hidden_size] float32, unnormalised."""
        return masked_mean(self.encode(ids, mask), mask)

    def sentence_embedding(self, ids: jax.Array, mask: jax.Array) -> jax.Array:
        """``pool`` at unit L2 norm (then sentence-transformers' ``Normalize``): [N, d].

        What ``SentenceTransformer("all-MiniLM-L6-v2").encode`` returns.
        """
        return l2_normalize(self.pool(ids, mask))
