"""Hugging Face checkpoint directories <-> this package's NNX text modules.

A checkpoint directory holds ``config.json`` and ``model.safetensors`` (or a
sharded ``model.safetensors.index.json``). Module attribute names mirror
Hugging Face's, so a flattened ``nnx.State`` path maps to a checkpoint name by
joining with dots and renaming the leaf: ``kernel`` -> ``weight`` (transposed:
Flax is [in, out], PyTorch [out, in]), ``embedding`` -> ``weight``, ``scale`` ->
``weight``.

Loading is strict: every parameter must be present with the expected shape,
and a name the module does not know is an error unless Hugging Face itself
ignores it for that architecture (tied copies, the other half of a model).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from safetensors import safe_open
from safetensors.numpy import save_file

from svm_jax.text.bert import BertModel, BertModelConfig
from svm_jax.text.clip import ClipTextModelConfig, CLIPTextModelWithProjection
from svm_jax.text.t5 import T5EncoderModel, T5ForConditionalGeneration, T5ModelConfig

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"

_T5_TIED = [r"^encoder\.embed_tokens\.weight$", r"^decoder\.embed_tokens\.weight$"]
IGNORED: dict[str, list[str]] = {
    "T5EncoderModel": [*_T5_TIED, r"^decoder\.", r"^lm_head\."],
    "T5ForConditionalGeneration": [
        *_T5_TIED,
        r"^decoder\.block\.0\.layer\.1\.EncDecAttention\.relative_attention_bias\.weight$",
    ],
    "CLIPTextModelWithProjection": [
        r"^text_model\.embeddings\.position_ids$",
        r"^vision_model\.",
        r"^visual_projection\.",
        r"^logit_scale$",
    ],
    "BertModel": [r"^embeddings\.position_ids$", r"^embeddings\.token_type_ids$"],
}
"""Checkpoint names Hugging Face skips when loading each architecture."""

ALIASES: dict[str, list[str]] = {
    "shared.weight": ["encoder.embed_tokens.weight", "decoder.embed_tokens.weight"],
}
"""Where a tied parameter may be stored instead (older T5 exports)."""

_LEAF = {"kernel": "weight", "embedding": "weight", "scale": "weight"}


# ---- names ---------------------------------------------------------------------------------


def hf_name(path: tuple[Any, ...]) -> str:
    """nnx state path -> Hugging Face parameter name."""
    *head, leaf = (str(p) for p in path)
    return ".".join([*head, _LEAF.get(leaf, leaf)])


def _to_hf(path: tuple[Any, ...], value: np.ndarray) -> np.ndarray:
    return value.T if path[-1] == "kernel" else value


def _params(module: nnx.Module) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """(path, Param variable) of every parameter, in state order."""
    yield from nnx.to_flat_state(nnx.state(module, nnx.Param))


def expected_shapes(module: nnx.Module) -> dict[str, tuple[int, ...]]:
    """Hugging Face name -> shape (in PyTorch layout) of every parameter of ``module``."""
    out = {}
    for path, var in _params(module):
        shape = tuple(var[...].shape)
        out[hf_name(path)] = shape[::-1] if path[-1] == "kernel" else shape
    return out


def hf_state_dict(module: nnx.Module) -> dict[str, np.ndarray]:
    """Hugging Face name -> float32 numpy array (PyTorch layout) of every parameter."""
    return {
        hf_name(p): np.ascontiguousarray(_to_hf(p, np.asarray(v[...], np.float32)))
        for p, v in _params(module)
    }


# ---- files ---------------------------------------------------------------------------------


def _require_dir(path: str) -> None:
    if not os.path.isdir(path):
        raise FileNotFoundError(f"checkpoint directory not found: {path}")


def read_config(path: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint directory; errors name the missing path."""
    path = os.fspath(path)
    _require_dir(path)
    cfg_path = os.path.join(path, CONFIG_FILE)
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"checkpoint config not found: {cfg_path}")
    with open(cfg_path) as f:
        return json.load(f)


def _weight_files(path: str) -> dict[str, str]:
    """Checkpoint name -> safetensors file holding it."""
    single, index = os.path.join(path, WEIGHTS_FILE), os.path.join(path, INDEX_FILE)
    if os.path.isfile(single):
        with safe_open(single, framework="numpy") as f:
            return dict.fromkeys(f.keys(), single)
    if os.path.isfile(index):
        with open(index) as f:
            weight_map = json.load(f)["weight_map"]
        return {k: os.path.join(path, v) for k, v in weight_map.items()}
    raise FileNotFoundError(f"checkpoint weights not found: {single} (nor {index})")


def _shape(file: str, name: str) -> tuple[int, ...]:
    with safe_open(file, framework="numpy") as f:
        return tuple(f.get_slice(name).get_shape())


def _read(file: str, name: str) -> np.ndarray:
    """One tensor as float32 numpy (bfloat16 / float16 files included)."""
    with safe_open(file, framework="flax") as f:
        return np.asarray(f.get_tensor(name).astype(jnp.float32))


# ---- matching ------------------------------------------------------------------------------


def _resolve(name: str, files: Mapping[str, str]) -> str | None:
    """The checkpoint name that holds parameter ``name`` (itself or a tied alias)."""
    for candidate in [name, *ALIASES.get(name, [])]:
        if candidate in files:
            return candidate
    return None


def _first_mismatch(
    expected: Mapping[str, tuple[int, ...]], files: Mapping[str, str], architecture: str
) -> str | None:
    """A sentence about the first name/shape mismatch, or None when the checkpoint fits."""
    used = set()
    for name, shape in expected.items():
        found = _resolve(name, files)
        if found is None:
            return f"parameter {name!r} (expected shape {shape}) is missing (found: none)"
        used.add(found)
        got = _shape(files[found], found)
        if got != shape:
            return f"parameter {name!r}: expected shape {shape}, found shape {got}"
    ignored = [re.compile(p) for p in IGNORED.get(architecture, [])]
    for name in files:
        if name not in used and not any(p.search(name) for p in ignored):
            got = _shape(files[name], name)
            return f"unexpected parameter {name!r} (expected: none, found shape {got})"
    return None


def load_weights(module: nnx.Module, path: str | os.PathLike) -> nnx.Module:
    """Fill ``module``'s parameters from the checkpoint directory ``path`` (in place).

    Raises ValueError naming the first mismatching parameter (name, expected
    shape, found shape) and the checkpoint path; FileNotFoundError naming a
    missing directory or file.
    """
    path = os.fspath(path)
    _require_dir(path)
    files = _weight_files(path)
    architecture = type(module).hf_architecture
    problem = _first_mismatch(expected_shapes(module), files, architecture)
    if problem is not None:
        raise ValueError(f"checkpoint {path} does not match {architecture}: {problem}")
    for p, var in _params(module):
        name = _resolve(hf_name(p), files)
        value = _read(files[name], name)
        var.set_value(jnp.asarray(_to_hf(p, value), dtype=var[...].dtype))
    return module


# ---- building ------------------------------------------------------------------------------

ARCHITECTURES = {
    cls.hf_architecture: cls
    for cls in (T5EncoderModel, T5ForConditionalGeneration, CLIPTextModelWithProjection, BertModel)
}


def _pick_architecture(hf: Mapping[str, Any], architecture: str | None) -> str:
    if architecture is not None:
        return architecture
    model_type = hf.get("model_type")
    if model_type in ("clip", "clip_text_model"):
        return "CLIPTextModelWithProjection"
    if model_type == "bert":
        return "BertModel"
    if model_type == "t5":
        names = hf.get("architectures") or ["T5ForConditionalGeneration"]
        return "T5EncoderModel" if names[0] == "T5EncoderModel" else "T5ForConditionalGeneration"
    raise ValueError(f"unsupported model_type {model_type!r} in config.json")


def model_config(hf: Mapping[str, Any], architecture: str, dtype: str = "float32") -> Any:
    """The module config for ``architecture`` from a ``config.json`` dict."""
    if architecture.startswith("CLIP"):
        return ClipTextModelConfig.from_hf(hf, dtype=dtype)
    if architecture == "BertModel":
        return BertModelConfig.from_hf(hf, dtype=dtype)
    return T5ModelConfig.from_hf(hf, dtype=dtype)


def load_checkpoint(
    path: str | os.PathLike, architecture: str | None = None, dtype: str = "float32"
) -> nnx.Module:
    """Build the module a Hugging Face checkpoint directory describes and load its weights.

    Args:
      path: directory with config.json and model.safetensors.
      architecture: one of ``ARCHITECTURES`` (T5EncoderModel,
        T5ForConditionalGeneration, CLIPTextModelWithProjection, BertModel);
        None = from config.json. A T5ForConditionalGeneration checkpoint loads as
        T5EncoderModel too (its decoder is ignored), and a full CLIPModel as
        CLIPTextModelWithProjection.
      dtype: compute dtype of the module.
    """
    hf = read_config(path)
    architecture = _pick_architecture(hf, architecture)
    if architecture not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {architecture!r}; known: {sorted(ARCHITECTURES)}")
    cls, cfg = ARCHITECTURES[architecture], model_config(hf, architecture, dtype)
    abstract = nnx.eval_shape(lambda: cls(cfg, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    module = nnx.merge(graphdef, _zeros_like(state))
    return load_weights(module, path)


def _zeros_like(state: nnx.State) -> nnx.State:
    """Concrete placeholder arrays for an abstract state (overwritten by the loader)."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), state)


def save_checkpoint(module: nnx.Module, path: str | os.PathLike) -> None:
    """Write ``module`` as a Hugging Face checkpoint (config.json + model.safetensors).

    ``transformers`` loads the directory with the matching ``*.from_pretrained``,
    and ``load_checkpoint`` reads it back.
    """
    path = os.fspath(path)
    os.makedirs(path, exist_ok=True)
    hf = module.config.to_hf(type(module).hf_architecture)
    with open(os.path.join(path, CONFIG_FILE), "w") as f:
        json.dump(hf, f, indent=2, sort_keys=True)
    save_file(hf_state_dict(module), os.path.join(path, WEIGHTS_FILE), metadata={"format": "pt"})
