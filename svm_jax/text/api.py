"""The functional face of the text package: build once, then pure functions inside jit.

    graphdef, state = nnx.split(build_encoder(cfg.text, rngs=nnx.Rngs(0)))
    tokens, mask = jax.jit(encode_text, static_argnums=0)(graphdef, state, ids, mask)

``state`` is an ``nnx.State`` pytree (carried in a train state, frozen or not);
``graphdef`` is static. Nothing here draws random numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.config import TextConfig
from svm_jax.text import minilm
from svm_jax.text.checkpoint import load_checkpoint
from svm_jax.text.clip import ClipTextModelConfig, CLIPTextModelWithProjection
from svm_jax.text.t5 import (
    T5EncoderModel,
    T5ForConditionalGeneration,
    T5ModelConfig,
    greedy_decode,
)

ENCODER_KINDS = ("t5", "clip", "minilm")


def build_encoder(cfg: TextConfig, kind: str | None = None, *, rngs: nnx.Rngs) -> nnx.Module:
    """A text encoder: from ``cfg.t5_dir`` / ``cfg.clip_dir`` when set, else random;
    "minilm" is always the pretrained all-MiniLM-L6-v2 from its PyPI package.

    Args:
      cfg: the text section of the config (for "minilm" only ``dtype`` is read:
        the sizes are the checkpoint's).
      kind: "t5" (T5EncoderModel) | "clip" (CLIPTextModelWithProjection) |
        "minilm" (BertModel, ``minilm.load_model``); None = ``cfg.encoder``.
      rngs: initialisation keys of a random encoder (unused when loading).
    """
    kind = kind or cfg.encoder
    if kind == "minilm":
        return minilm.load_model(dtype=cfg.dtype)
    if kind == "t5":
        if cfg.t5_dir:
            return load_checkpoint(cfg.t5_dir, "T5EncoderModel", cfg.dtype)
        return T5EncoderModel(T5ModelConfig.from_text_config(cfg), rngs=rngs)
    if kind == "clip":
        if cfg.clip_dir:
            return load_checkpoint(cfg.clip_dir, "CLIPTextModelWithProjection", cfg.dtype)
        return CLIPTextModelWithProjection(ClipTextModelConfig.from_text_config(cfg), rngs=rngs)
    raise ValueError(f"unknown text encoder kind {kind!r}; known: {ENCODER_KINDS}")


def instruction_tokenizer(cfg: TextConfig, kind: str | None = None):
    """The tokenizer an encoder of ``build_encoder(cfg, kind)`` reads: all-MiniLM-L6-v2's
    WordPiece one for "minilm", None for the others (they read the run's tokenizer)."""
    return minilm.load_tokenizer() if (kind or cfg.encoder) == "minilm" else None


def build_seq2seq(cfg: TextConfig, *, rngs: nnx.Rngs) -> T5ForConditionalGeneration:
    """A T5 encoder-decoder (the summarizer's text decoder): ``cfg.t5_dir`` or random."""
    if cfg.t5_dir:
        return load_checkpoint(cfg.t5_dir, "T5ForConditionalGeneration", cfg.dtype)
    return T5ForConditionalGeneration(T5ModelConfig.from_text_config(cfg), rngs=rngs)


def encode_text(
    graphdef: nnx.GraphDef, state: nnx.State, ids: jax.Array, mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Contextual token embeddings T of a text encoder.

    Args:
      graphdef, state: ``nnx.split`` of any module from ``build_encoder`` / ``build_seq2seq``.
      ids: int32 [N, L]; mask: [N, L] 1 on real tokens.

    Returns:
      tokens [N, L, d] (d = d_model / hidden_size) and the mask, unchanged, [N, L].
    """
    model = nnx.merge(graphdef, state)
    return model.encode(ids, mask), mask


def pooled_embedding(
    graphdef: nnx.GraphDef, state: nnx.State, ids: jax.Array, mask: jax.Array
) -> jax.Array:
    """One vector per text: CLIP's projected end-token state [N, projection_dim], or
    T5's / BERT's masked mean of token states [N, d_model] (for all-MiniLM-L6-v2,
    sentence-transformers' mean pooling). Unnormalised."""
    return nnx.merge(graphdef, state).pool(ids, mask)


def normalized_embedding(
    graphdef: nnx.GraphDef, state: nnx.State, ids: jax.Array, mask: jax.Array
) -> jax.Array:
    """``pooled_embedding`` scaled to unit L2 norm: [N, d_proj] (cosine = dot product);
    for all-MiniLM-L6-v2, its sentence embedding (sentence-transformers' ``Normalize``)."""
    e = pooled_embedding(graphdef, state, ids, mask)
    return e / jnp.maximum(jnp.linalg.norm(e, axis=-1, keepdims=True), 1e-8)


def generate(
    graphdef: nnx.GraphDef,
    state: nnx.State,
    enc: jax.Array,
    enc_mask: jax.Array,
    max_new_tokens: int,
) -> jax.Array:
    """Greedy text from a T5 seq2seq given encoder states.

    Args:
      graphdef, state: ``nnx.split`` of a ``T5ForConditionalGeneration``.
      enc: [N, S, d_model] states of any encoder; enc_mask: [N, S].
      max_new_tokens: T (static).

    Returns:
      int32 [N, T + 1]: the decoder start token then T tokens (pad after eos).
    """
    return greedy_decode(nnx.merge(graphdef, state), enc, enc_mask, max_new_tokens)
