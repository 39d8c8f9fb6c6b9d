"""Tokenizers: any local Hugging Face tokenizer directory, or one trained here.

Both paths end in the same place: a directory in Hugging Face format that
``load_tokenizer`` opens with ``transformers.AutoTokenizer``. The offline default
is ``train_tokenizer(corpus, vocab_size, out_dir)``: a lower-casing BPE
trained on the task language the caller hands in, saved with ``save_pretrained``.

Special tokens of a trained tokenizer follow T5's ids: ``<pad>`` 0, ``</s>`` 1,
``<unk>`` 2, then ``<s>`` 3; every encoded text ends in ``</s>``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import tokenizers
from tokenizers import decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

PAD, EOS, UNK, BOS = "<pad>", "</s>", "<unk>", "<s>"
SPECIAL_TOKENS = (PAD, EOS, UNK, BOS)
"""Trained tokenizers' special tokens, in id order (pad 0, eos 1, unk 2, bos 3)."""


def _bpe(corpus: Sequence[str], vocab_size: int) -> tokenizers.Tokenizer:
    """A lower-casing BPE trained on ``corpus``; appends ``</s>`` to every text.

    BPE over SentencePiece-style pieces (``▁`` marks a word start, as in T5's
    vocabulary), punctuation split off. Chosen for determinism: the
    ``tokenizers`` WordPiece trainer, and BPE with an end-of-word suffix, break
    ties in hash order, so two runs on one corpus would give different ids.
    """
    tok = tokenizers.Tokenizer(models.BPE(unk_token=UNK))
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFD(), normalizers.Lowercase(), normalizers.StripAccents()]
    )
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Punctuation("isolated"), pre_tokenizers.Metaspace()]
    )
    tok.decoder = decoders.Metaspace()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS))
    tok.train_from_iterator(list(corpus), trainer=trainer)
    eos_id = tok.token_to_id(EOS)
    tok.post_processor = processors.TemplateProcessing(
        single=f"$A {EOS}", pair=f"$A {EOS} $B {EOS}", special_tokens=[(EOS, eos_id)]
    )
    return tok


def train_tokenizer(
    corpus: Sequence[str], vocab_size: int, out_dir: str | os.PathLike
) -> PreTrainedTokenizerBase:
    """Train a small lower-casing BPE on ``corpus`` and save it in HF format.

    Deterministic: the same corpus and vocab_size give the same ids.

    Args:
      corpus: texts of the task language (instructions, descriptions, paraphrases).
      vocab_size: upper bound on the vocabulary (the trainer may stop below it).
      out_dir: directory written with ``save_pretrained`` (created if missing).

    Returns:
      The tokenizer as ``load_tokenizer(out_dir)`` returns it.
    """
    if not corpus:
        raise ValueError("train_tokenizer needs a non-empty corpus")
    if vocab_size <= len(SPECIAL_TOKENS):
        raise ValueError(f"vocab_size {vocab_size} leaves no room beside the special tokens")
    fast = PreTrainedTokenizerFast(
        tokenizer_object=_bpe(corpus, vocab_size),
        pad_token=PAD,
        eos_token=EOS,
        unk_token=UNK,
        bos_token=BOS,
        padding_side="right",
        truncation_side="right",
    )
    os.makedirs(out_dir, exist_ok=True)
    fast.save_pretrained(os.fspath(out_dir))
    return load_tokenizer(out_dir)


def load_tokenizer(path: str | os.PathLike) -> PreTrainedTokenizerBase:
    """Open a local Hugging Face tokenizer directory (trained here or downloaded).

    Raises FileNotFoundError naming ``path`` when the directory is missing.
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"tokenizer directory not found: {path}")
    return AutoTokenizer.from_pretrained(path)


def _ensure_end(ids: np.ndarray, mask: np.ndarray, eos_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Make the last real token of every row ``eos_id`` (appended, or written over a full row)."""
    ids, mask = ids.copy(), mask.copy()
    lengths = mask.sum(axis=1)
    for row, n in enumerate(lengths):
        if n > 0 and ids[row, n - 1] == eos_id:
            continue
        pos = min(n, ids.shape[1] - 1)
        ids[row, pos], mask[row, pos] = eos_id, 1
    return ids, mask


def encode(
    tok: PreTrainedTokenizerBase,
    texts: Sequence[str],
    max_len: int,
    *,
    add_special_tokens: bool = True,
    ensure_eos: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Tokenize, truncate and right-pad ``texts`` to ``max_len`` tokens.

    Args:
      tok: a tokenizer from ``load_tokenizer`` / ``train_tokenizer``.
      texts: N strings.
      max_len: L, token slots per text.
      add_special_tokens: let the tokenizer add its own (T5: ``</s>``; CLIP: bos + eos).
      ensure_eos: end every row with the tokenizer's eos token even when the
        tokenizer does not add one or truncation cut it off (CLIP pools there).

    Returns:
      ids: int32 [N, L], padded with the tokenizer's pad id.
      mask: int32 [N, L], 1 on real tokens (eos included), 0 on padding.
    """
    if tok.pad_token_id is None:
        raise ValueError("tokenizer has no pad token; set tok.pad_token before encoding")
    out = tok(
        list(texts),
        add_special_tokens=add_special_tokens,
        max_length=max_len,
        truncation=True,
        padding="max_length",
        return_attention_mask=True,
    )
    ids = np.asarray(out["input_ids"], dtype=np.int32).reshape(len(texts), max_len)
    mask = np.asarray(out["attention_mask"], dtype=np.int32).reshape(len(texts), max_len)
    if ensure_eos:
        if tok.eos_token_id is None:
            raise ValueError("ensure_eos=True but the tokenizer has no eos token")
        ids, mask = _ensure_end(ids, mask, tok.eos_token_id)
    return ids, mask
