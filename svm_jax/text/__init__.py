"""Text: tokenizers, T5-, CLIP- and BERT-style text encoders in Flax NNX, HF checkpoint I/O;
all-MiniLM-L6-v2 from its PyPI package (``minilm``).

Imports nothing of svm_jax but ``svm_jax.config``.
"""

from svm_jax.text import minilm
from svm_jax.text.api import (
    build_encoder,
    build_seq2seq,
    encode_text,
    generate,
    instruction_tokenizer,
    normalized_embedding,
    pooled_embedding,
)
from svm_jax.text.bert import BertModel, BertModelConfig
from svm_jax.text.checkpoint import load_checkpoint, load_weights, save_checkpoint
from svm_jax.text.clip import ClipTextModelConfig, CLIPTextModelWithProjection
from svm_jax.text.t5 import (
    T5EncoderModel,
    T5ForConditionalGeneration,
    T5ModelConfig,
    greedy_decode,
)
from svm_jax.text.tokenizer import encode, load_tokenizer, train_tokenizer

__all__ = [
    "BertModel",
    "BertModelConfig",
    "CLIPTextModelWithProjection",
    "ClipTextModelConfig",
    "T5EncoderModel",
    "T5ForConditionalGeneration",
    "T5ModelConfig",
    "build_encoder",
    "instruction_tokenizer",
    "build_seq2seq",
    "encode",
    "encode_text",
    "generate",
    "greedy_decode",
    "load_checkpoint",
    "load_tokenizer",
    "load_weights",
    "minilm",
    "normalized_embedding",
    "pooled_embedding",
    "save_checkpoint",
    "train_tokenizer",
]
