"""Configuration: frozen dataclasses (static: shapes, code paths) and named presets.

Static fields decide shapes and code paths, so changing one recompiles. Knobs
that may be vmapped (ablation gates, noise levels) are arrays at run time and
live in NamedTuples next to the code that uses them.

Each section is owned by one package: ``EnvConfig`` by ``svm_jax.env``,
``TextConfig`` by ``svm_jax.text``, ``ModelConfig`` by ``svm_jax.models``.
"""

from __future__ import annotations

import dataclasses
from typing import Any


PROPRIO_DIM = 10
"""Proprioception: end-effector position (3), rotation as two matrix columns (6), gripper width (1)."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The MJX tabletop world.

    Observation shapes follow from these fields: rgb [H, W, 3], depth [H, W, 1],
    boxes [K, 4], box_mask [K], poses [K, K, 4], proprio [PROPRIO_DIM] with
    H = W = image_size and K = max_objects.
    """

    image_size: int = 32
    """Square camera resolution in pixels."""
    max_objects: int = 6
    """K: object slots in the scene (on-table objects + parked spares)."""
    min_on_table: int = 3
    """Fewest objects placed on the table (task objects + distractors)."""
    distractors: str = "none"
    """Extra objects on the table: none | medium | high."""
    depth_noise: float = 0.0
    """Std of multiplicative Gaussian depth noise (0.1 = 10 % of depth)."""
    box_noise: float = 0.0
    """Std of Gaussian detector noise on boxes, in normalised image units."""
    box_dropout: float = 0.0
    """Probability that a visible object's box is dropped (masked)."""
    paraphrase: str = "canonical"
    """Instruction phrasing: canonical | train (paraphrases) | heldout."""
    physics_dt: float = 0.005
    """MuJoCo timestep in seconds."""
    substeps: int = 10
    """Physics steps per control step (control rate = 1 / (dt * substeps))."""
    episode_steps: int = 100
    """Control steps per atomic-task episode."""
    long_horizon_steps: int = 600
    """Control steps per long-horizon episode."""
    chain_min: int = 5
    chain_max: int = 10
    """Atomic tasks per long-horizon chain."""
    ik_damping: float = 0.05
    """Damping lambda of the least-squares IK."""
    ik_iters: int = 2
    """Gauss-Newton iterations of the IK per control step."""
    panda_xml: str = ""
    """Path to a Panda MJCF; empty = gymnasium-robotics' Franka, fitted to primitives."""
    render_meshes: bool = False
    """Keep the Panda's visual meshes in the model (slower ray casting)."""
    camera_fovy: float = 58.0
    """Vertical field of view of the scene camera, degrees."""
    obs_mode: str = "full"
    """full (images + primitives) | state (one vector, for brax's PPO)."""
    task_bank_size: int = 512
    """Task specs sampled on the host and drawn from inside jitted resets."""
    instruction_len: int = 48
    """Token slots for the instruction (padded)."""


@dataclasses.dataclass(frozen=True)
class TextConfig:
    """Tokenizer and frozen text encoders (owned by ``svm_jax.text``).

    Shapes: token ids and mask [N, max_len]; encoder tokens [N, max_len, d_model];
    pooled embedding [N, projection_dim] (clip) or [N, d_model] (t5, masked mean).
    The sizes below build a random / framework-trained encoder; a checkpoint
    directory, when given, brings its own sizes in its config.json.
    """

    encoder: str = "t5"
    """Instruction encoder T: t5 | clip (CLIPScore always uses a clip encoder)."""
    tokenizer_dir: str = ""
    """Local Hugging Face tokenizer directory; empty = train one on the task corpus."""
    t5_dir: str = ""
    """Local HF T5 checkpoint directory (config.json + model.safetensors); empty = none."""
    clip_dir: str = ""
    """Local HF CLIP text checkpoint directory; empty = none."""
    vocab_size: int = 512
    max_len: int = 48
    """Token slots per text (padded / truncated)."""
    d_model: int = 64
    num_layers: int = 2
    num_decoder_layers: int = 2
    """T5 decoder blocks (the trajectory summarizer's text decoder)."""
    num_heads: int = 4
    d_kv: int = 16
    """Per-head width of T5 attention (T5 does not tie it to d_model / num_heads)."""
    d_ff: int = 128
    relative_buckets: int = 32
    """T5 relative-position buckets (relative_attention_num_buckets)."""
    relative_max_distance: int = 128
    """T5 relative_attention_max_distance."""
    feed_forward: str = "relu"
    """T5 feed_forward_proj: relu (dense-relu-dense) | gated-gelu (T5 v1.1)."""
    layer_norm_eps: float = 1e-6
    projection_dim: int = 64
    """CLIP text projection width (the CLIPScore embedding)."""
    clip_act: str = "quick_gelu"
    """CLIP MLP activation (hidden_act)."""
    dtype: str = "float32"
    """Compute dtype of the encoders; parameters stay float32."""


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The SpatialVLA-Mamba policy (owned by ``svm_jax.models``)."""

    d_model: int = 64
    decoder: str = "mamba"
    """mamba | transformer"""


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "tiny"
    seed: int = 0
    env: EnvConfig = EnvConfig()
    text: TextConfig = TextConfig()
    model: ModelConfig = ModelConfig()


PRESETS: dict[str, Config] = {
    "tiny": Config(),
    "paper": Config(
        name="paper",
        env=EnvConfig(image_size=224, max_objects=8),
        text=TextConfig(
            vocab_size=32128,
            d_model=768,
            num_layers=12,
            num_decoder_layers=12,
            num_heads=12,
            d_kv=64,
            d_ff=3072,
            projection_dim=512,
        ),
        model=ModelConfig(d_model=768),
    ),
}


def get_preset(name: str) -> Config:
    """The named preset; raises ValueError naming the unknown preset."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}")
    return PRESETS[name]


def replace(cfg: Any, **changes: Any) -> Any:
    """dataclasses.replace, re-exported for brevity."""
    return dataclasses.replace(cfg, **changes)
