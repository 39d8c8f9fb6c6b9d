"""Dilated ResNet-18 for the depth branch.

Standard ResNet-18 layout (7x7/2 stem, 3x3/2 max-pool, four stages of two basic
blocks, widths w, 2w, 4w, 8w), except:

* GroupNorm replaces BatchNorm, so the network is a pure function of its input
  with no batch statistics (no train/eval mode, no cross-sample coupling: one
  sample's output never depends on another's, which the ablation gates rely on).
* Once the running stride reaches ``output_stride``, later stages keep the
  resolution and dilate their 3x3 convolutions instead (DeepLab-style):
  output_stride 16 dilates stage 4 by 2; output_stride 8 dilates stages 3 and 4
  by 2 and 4.

The depth map enters as log(1 + depth) (metres), a scale that keeps near and far
geometry in range; depth is clipped to [0, MAX_DEPTH] (rays that hit nothing may be
inf) and NaN becomes 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

MAX_DEPTH = 10.0
"""Metres; farther (or infinite) depth is clipped to this."""


class BasicBlock(nnx.Module):
    """Two 3x3 convs with GroupNorm and a projection shortcut when shapes change."""

    def __init__(
        self, c_in: int, c_out: int, stride: int, dilation: int, groups: int, *, rngs: nnx.Rngs
    ):
        self.conv1 = nnx.Conv(
            c_in, c_out, (3, 3), strides=stride, kernel_dilation=dilation, use_bias=False, rngs=rngs
        )
        self.gn1 = nnx.GroupNorm(c_out, num_groups=groups, rngs=rngs)
        self.conv2 = nnx.Conv(
            c_out, c_out, (3, 3), kernel_dilation=dilation, use_bias=False, rngs=rngs
        )
        self.gn2 = nnx.GroupNorm(
            c_out, num_groups=groups, scale_init=nnx.initializers.zeros, rngs=rngs
        )
        self.has_proj = stride != 1 or c_in != c_out
        if self.has_proj:
            self.proj = nnx.Conv(c_in, c_out, (1, 1), strides=stride, use_bias=False, rngs=rngs)
            self.proj_gn = nnx.GroupNorm(c_out, num_groups=groups, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, h, w, c_in] -> [B, h/stride, w/stride, c_out]."""
        y = jax.nn.relu(self.gn1(self.conv1(x)))
        y = self.gn2(self.conv2(y))
        skip = self.proj_gn(self.proj(x)) if self.has_proj else x
        return jax.nn.relu(y + skip)


def stage_plan(output_stride: int, num_stages: int = 4) -> list[tuple[int, int]]:
    """(stride, dilation) of each stage's first block; the stem already divides by 4."""
    if output_stride not in (4, 8, 16, 32):
        raise ValueError(f"output_stride must be 4, 8, 16 or 32, got {output_stride}")
    plan, current, dilation = [], 4, 1
    for i in range(num_stages):
        stride = 1 if i == 0 else 2
        if current * stride > output_stride:
            dilation *= stride
            stride = 1
        current *= stride
        plan.append((stride, dilation))
    return plan


class DilatedResNet18(nnx.Module):
    """depth [B, H, W, 1] -> feature map [B, H/os, W/os, 8*width]."""

    def __init__(
        self,
        width: int,
        blocks: tuple[int, ...],
        output_stride: int,
        groups: int,
        *,
        rngs: nnx.Rngs,
    ):
        self.stem = nnx.Conv(1, width, (7, 7), strides=2, use_bias=False, rngs=rngs)
        self.stem_gn = nnx.GroupNorm(width, num_groups=groups, rngs=rngs)
        layers, c_in = [], width
        for i, ((stride, dilation), n) in enumerate(
            zip(stage_plan(output_stride, len(blocks)), blocks, strict=True)
        ):
            c_out = width * 2**i
            for j in range(n):
                first = j == 0
                layers.append(
                    BasicBlock(c_in, c_out, stride if first else 1, dilation, groups, rngs=rngs)
                )
                c_in = c_out
        self.layers = nnx.List(layers)
        self.out_features = c_in

    def __call__(self, depth: jax.Array) -> jax.Array:
        """depth: [B, H, W, 1] metres -> [B, H/os, W/os, out_features]."""
        depth = jnp.nan_to_num(depth, nan=0.0, posinf=MAX_DEPTH, neginf=0.0)
        x = jnp.log1p(jnp.clip(depth, 0.0, MAX_DEPTH))
        x = jax.nn.relu(self.stem_gn(self.stem(x)))
        x = nnx.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")
        for layer in self.layers:
            x = layer(x)
        return x
