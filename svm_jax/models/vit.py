"""Vision Transformer for the RGB branch (paper: ViT-B/16 at 224x224).

No class token: the encoder wants patch-level embeddings V_RGB [N, d] with
N = (image_size / patch)^2. Pre-LN blocks, learned position embeddings, final LN.
Pretrained ImageNet-21K weights cannot be downloaded here, so it starts random.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.models.layers import SelfAttentionBlock


class ViT(nnx.Module):
    """rgb [B, H, W, 3] -> patch tokens [B, N, width]."""

    def __init__(
        self,
        image_size: int,
        patch: int,
        width: int,
        depth: int,
        num_heads: int,
        mlp_ratio: int,
        *,
        rngs: nnx.Rngs,
    ):
        if image_size % patch:
            raise ValueError(f"image_size={image_size} is not divisible by patch={patch}")
        self.patch = patch
        self.grid = image_size // patch
        self.embed = nnx.Conv(
            3, width, (patch, patch), strides=(patch, patch), padding="VALID", rngs=rngs
        )
        n = self.grid * self.grid
        self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (1, n, width)))
        self.blocks = nnx.List(
            [SelfAttentionBlock(width, num_heads, mlp_ratio, rngs=rngs) for _ in range(depth)]
        )
        self.ln = nnx.LayerNorm(width, rngs=rngs)

    def __call__(self, rgb: jax.Array) -> jax.Array:
        """rgb: [B, H, W, 3] in [0, 1] -> [B, N, width], row-major patch order."""
        x = self.embed(rgb * 2.0 - 1.0)
        x = x.reshape(x.shape[0], -1, x.shape[-1]) + self.pos[...]
        for block in self.blocks:
            x = block(x)
        return self.ln(x)


def grid_tokens(fmap: jax.Array, grid: int) -> jax.Array:
    """Average-pool a feature map onto a grid x grid lattice and flatten it.

    fmap: [B, h, w, C] with h, w multiples of grid -> [B, grid*grid, C] (row-major).
    """
    b, h, w, c = fmap.shape
    if h % grid or w % grid:
        raise ValueError(f"feature map {h}x{w} does not pool onto a {grid}x{grid} grid")
    fmap = fmap.reshape(b, grid, h // grid, grid, w // grid, c)
    return jnp.mean(fmap, axis=(2, 4)).reshape(b, grid * grid, c)
