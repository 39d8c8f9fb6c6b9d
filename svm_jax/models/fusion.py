"""Cross-modal fusion (eq. 4) and the per-step decoder input x_t.

Tokens X = [V_RGB (N) | V_Depth (N) | O (K) | E_P (K*K)] (E_P only with
``ModelConfig.pair_tokens``), each modality projected to d and tagged with a learned
type embedding (grid tokens also share a learned 2-D position embedding). O are object
tokens: slot k's box token E_B, the mean of its pair tokens E_P(k, .), and the RGB and depth features pooled inside
its box (RoIAlign on the ViT grid, on the image's pixels, which keeps the object's
colour that the coarse grid blurs, and on the ResNet map: ``geometry.roi_align``), as a
detector's crop would give them. H = Attn(X, T): pre-LN blocks of masked
self-attention over X, cross-attention from X to the text tokens T, and an MLP.

The step input x_t pools H with the paper's modality-specific gates:

* instruction-guided text attention: a learned query, shifted by the masked mean
  of the instruction, attends over the text tokens (so content words such as
  "push" / "rotate" can dominate the pooled instruction vector);
* instruction-guided object pointers: two queries from the pooled instruction (the
  object the task moves, A, and its reference, B) score the object tokens of H, and
  each pools them by its softmax over the present objects (which objects the
  instruction names; the logits ``StepInput`` returns are what pretraining
  supervises, ``pretrain.pointer_loss``), and each also pools the named objects' own
  hand features past the fusion; with ``ModelConfig.pointed_pair`` the two pointers also
  pool the pose of B relative to A (the pair (A, B)'s, at the same fixed scales);
* instruction-guided visual pooling: a learned query, shifted by that pooled
  instruction, attends over H; spatial tokens (depth, boxes, poses) get their
  softmax weight multiplied by alpha_geo (a learned scalar, > 0, initialised
  from ``ModelConfig.alpha_geo_init``), i.e. log(alpha_geo) is added to their logits;
* embeddings of proprioception and of the previous action.

Ablation gates are arrays (``Gates``); a gate of 0 masks its tokens in every
attention and zeroes them, so the output is exactly independent of that input.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.models.geometry import HAND_FEATURES
from svm_jax.models.layers import MLP, MultiHeadAttention, zero_masked

TOKEN_KINDS = ("rgb", "depth", "object", "pair")
"""The kinds of fused token, in order (``Fusion.tokens``' kinds index it)."""
POINTERS = 2
"""Object pointers of the step input: the object a task moves (A) and its reference (B)."""


class Gates(NamedTuple):
    """Shape-preserving ablation gates, float arrays of shape [] or [B] (1 = on).

    use_depth: 0 removes the depth tokens. use_geometry: 0 removes box and pose
    tokens. rgb_only: 1 removes both (RGB + text only). Values are thresholded
    at 0.5; vmap over a stacked Gates to run several variants in one call.
    """

    use_depth: jax.Array
    use_geometry: jax.Array
    rgb_only: jax.Array

    @classmethod
    def make(
        cls, use_depth: float = 1.0, use_geometry: float = 1.0, rgb_only: float = 0.0
    ) -> Gates:
        """Gates from Python numbers (or arrays)."""
        f = lambda v: jnp.asarray(v, jnp.float32)
        return cls(f(use_depth), f(use_geometry), f(rgb_only))


def modality_masks(
    gates: Gates, box_mask: jax.Array, pair_mask: jax.Array, batch: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per-token validity after gating: depth [B], boxes [B, K], pairs [B, K*K] (bool)."""
    g = lambda v: jnp.broadcast_to(jnp.asarray(v), (batch,))
    not_rgb_only = g(gates.rgb_only) < 0.5
    depth_on = (g(gates.use_depth) > 0.5) & not_rgb_only
    geo_on = (g(gates.use_geometry) > 0.5) & not_rgb_only
    return depth_on, (box_mask > 0.5) & geo_on[:, None], (pair_mask > 0.5) & geo_on[:, None]


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """x: [B, L, d]; mask: [B, L] -> [B, d] (zeros if nothing is valid)."""
    m = mask.astype(x.dtype)[..., None]
    return jnp.sum(x * m, axis=1) / jnp.maximum(jnp.sum(m, axis=1), 1.0)


class FusionBlock(nnx.Module):
    """x + SelfAttn(LN x); x + CrossAttn(LN x, T); x + MLP(LN x), all masked."""

    def __init__(self, d: int, num_heads: int, mlp_ratio: int, *, rngs: nnx.Rngs):
        self.ln_self = nnx.LayerNorm(d, rngs=rngs)
        self.self_attn = MultiHeadAttention(d, d, d, num_heads, rngs=rngs)
        self.ln_cross = nnx.LayerNorm(d, rngs=rngs)
        self.cross_attn = MultiHeadAttention(d, d, d, num_heads, rngs=rngs)
        self.ln_mlp = nnx.LayerNorm(d, rngs=rngs)
        self.mlp = MLP((d, mlp_ratio * d, d), rngs=rngs)

    def __call__(
        self, x: jax.Array, x_mask: jax.Array, text: jax.Array, text_mask: jax.Array
    ) -> jax.Array:
        """x: [B, M, d]; x_mask: bool [B, M]; text: [B, L, d]; text_mask: bool [B, L]."""
        h = self.ln_self(x)
        x = x + self.self_attn(h, h, x_mask[:, None, :])
        x = x + self.cross_attn(self.ln_cross(x), text, text_mask[:, None, :])
        x = x + self.mlp(self.ln_mlp(x))
        return zero_masked(x, x_mask)


class StepInput(nnx.Module):
    """Pools fused tokens H into the decoder input x_t [B, d]."""

    def __init__(
        self,
        d: int,
        num_heads: int,
        proprio_dim: int,
        action_dim: int,
        alpha_geo: float,
        geo_dim: int,
        pair_dim: int = 0,
        *,
        rngs: nnx.Rngs,
    ):
        init = nnx.initializers.normal(0.02)
        self.text_query = nnx.Param(init(rngs.params(), (1, 1, d)))
        self.text_ctx = nnx.Linear(d, d, rngs=rngs)
        self.text_pool = MultiHeadAttention(d, d, d, num_heads, rngs=rngs)
        self.ptr_query = nnx.Linear(d, POINTERS * d, rngs=rngs)
        self.ptr_key = nnx.Linear(d, d, rngs=rngs)
        self.pointed = MLP((POINTERS * geo_dim + pair_dim, d, d), rngs=rngs)
        self.vis_query = nnx.Param(init(rngs.params(), (1, 1, d)))
        self.vis_ctx = nnx.Linear(d, d, rngs=rngs)
        self.vis_pool = MultiHeadAttention(d, d, d, num_heads, rngs=rngs)
        self.log_alpha_geo = nnx.Param(jnp.asarray(math.log(alpha_geo), jnp.float32))
        self.proprio = MLP((proprio_dim, d, d), rngs=rngs)
        self.prev_action = nnx.Linear(action_dim, d, rngs=rngs)
        self.ln = nnx.LayerNorm((5 + POINTERS) * d, rngs=rngs)
        self.out = nnx.Linear((5 + POINTERS) * d, d, rngs=rngs)

    def __call__(
        self,
        h: jax.Array,
        h_mask: jax.Array,
        kinds: jax.Array,
        text: jax.Array,
        text_mask: jax.Array,
        proprio: jax.Array,
        prev_action: jax.Array,
        objects: jax.Array,
        obj_mask: jax.Array,
        geo: jax.Array,
        pair_geo: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """h: [B, M, d]; h_mask: bool [B, M]; kinds: [M] token kinds (``TOKEN_KINDS``:
        depth, object and pair tokens are spatial); text: [B, L, d]; text_mask: bool
        [B, L]; proprio: [B, P]; prev_action: [B, 7]; objects: [B, K, d], H's object
        tokens; obj_mask: bool [B, K]; geo: [B, K, geo_dim], each object's own geometric
        features (zero where absent), which the pointers also pool, past the fusion, so the
        action sees the named objects' poses directly; pair_geo: [B, K, K, pair_dim], each
        pair's geometric features (zero where either is absent), of which the pointers pool
        the pair (A, B) (None: none). Returns x_t [B, d] and the pointer logits
        [B, POINTERS, K] (-1e9 at absent objects)."""
        b, d = h.shape[0], h.shape[-1]
        spatial = (kinds > 0).astype(h.dtype)
        q_t = self.text_query[...] + self.text_ctx(masked_mean(text, text_mask))[:, None]
        t_pool = self.text_pool(q_t, text, text_mask[:, None, :])
        q_o = self.ptr_query(t_pool[:, 0]).reshape(b, POINTERS, d)
        logits = jnp.einsum("bpd,bkd->bpk", q_o, self.ptr_key(objects)) / math.sqrt(d)
        logits = jnp.where(obj_mask[:, None, :], logits, -1e9)
        w = jax.nn.softmax(logits, axis=-1)
        o_pool = jnp.einsum("bpk,bkd->bpd", w, objects)
        g_pool = jnp.einsum("bpk,bkf->bpf", w, geo).reshape(b, -1)
        if pair_geo is not None:  # the pair (A, B): weights w_A(i) w_B(j)
            ab = jnp.einsum("bi,bj,bijf->bf", w[:, 0], w[:, 1], pair_geo)
            g_pool = jnp.concatenate([g_pool, ab], axis=-1)
        q_v = self.vis_query[...] + self.vis_ctx(t_pool)
        bias = jnp.broadcast_to(spatial * self.log_alpha_geo[...], (b, spatial.shape[0]))
        v_pool = self.vis_pool(q_v, h, h_mask[:, None, :], logit_bias=bias)
        feats = [v_pool[:, 0], o_pool.reshape(b, POINTERS * d), self.pointed(g_pool),
                 t_pool[:, 0], self.proprio(proprio), self.prev_action(prev_action)]  # fmt: skip
        return self.out(self.ln(jnp.concatenate(feats, axis=-1))), logits


class Fusion(nnx.Module):
    """Projects each modality to d, fuses with text (eq. 4), pools to x_t."""

    def __init__(
        self,
        *,
        d: int,
        d_rgb: int,
        d_depth: int,
        d_text: int,
        grid: int,
        num_layers: int,
        num_heads: int,
        mlp_ratio: int,
        proprio_dim: int,
        action_dim: int,
        alpha_geo: float,
        pair_tokens: bool,
        pointed_pair: bool = False,
        rngs: nnx.Rngs,
    ):
        init = nnx.initializers.normal(0.02)
        self.pair_tokens = pair_tokens
        self.rgb_proj = nnx.Linear(d_rgb, d, rngs=rngs)
        self.depth_proj = nnx.Linear(d_depth, d, rngs=rngs)
        self.text_proj = nnx.Linear(d_text, d, rngs=rngs)
        self.text_ln = nnx.LayerNorm(d, rngs=rngs)
        self.obj_rgb = nnx.Linear(d_rgb + 3, d, rngs=rngs)
        self.obj_depth = nnx.Linear(d_depth, d, rngs=rngs)
        self.obj_pairs = nnx.Linear(d, d, rngs=rngs)
        self.grid_pos = nnx.Param(init(rngs.params(), (1, grid * grid, d)))
        self.type_embed = nnx.Param(init(rngs.params(), (4, d)))
        self.blocks = nnx.List(
            [FusionBlock(d, num_heads, mlp_ratio, rngs=rngs) for _ in range(num_layers)]
        )
        self.ln = nnx.LayerNorm(d, rngs=rngs)
        self.step_input = StepInput(
            d, num_heads, proprio_dim, action_dim, alpha_geo, HAND_FEATURES,
            HAND_FEATURES if pointed_pair else 0, rngs=rngs,
        )  # fmt: skip

    def objects(
        self,
        e_b: jax.Array,
        pairs: jax.Array,
        roi_rgb: jax.Array,
        roi_depth: jax.Array,
        depth_on: jax.Array,
    ) -> jax.Array:
        """Object tokens O [B, K, d]: box token e_b [B, K, d] + its pooled pair tokens
        [B, K, d] + RGB [B, K, d_rgb + 3] (ViT features and the pixels' colour) and depth
        [B, K, d_depth] features inside its box;
        depth_on [B] = False drops the depth part (the depth gate)."""
        depth = self.obj_depth(roi_depth) * depth_on[:, None, None].astype(e_b.dtype)
        return e_b + self.obj_pairs(pairs) + self.obj_rgb(roi_rgb) + depth

    def tokens(
        self,
        v_rgb: jax.Array,
        v_depth: jax.Array,
        objects: jax.Array,
        e_p: jax.Array,
        masks: tuple[jax.Array, jax.Array, jax.Array],
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Concatenated tokens X [B, M, d], mask bool [B, M], kinds [M] (``TOKEN_KINDS``).
        Without ``pair_tokens`` X ends at the object tokens (which pool the pairs)."""
        depth_on, box_on, pair_on = masks
        b, n = v_rgb.shape[:2]
        te = self.type_embed[...]
        parts = [
            self.rgb_proj(v_rgb) + self.grid_pos[...] + te[0],
            self.depth_proj(v_depth) + self.grid_pos[...] + te[1],
            objects + te[2],
        ]
        masks_ = [jnp.ones((b, n), bool), jnp.broadcast_to(depth_on[:, None], (b, n)), box_on]
        if self.pair_tokens:
            parts.append(e_p + te[3])
            masks_.append(pair_on)
        mask = jnp.concatenate(masks_, axis=1)
        sizes = [p.shape[1] for p in parts]
        kinds = jnp.concatenate([jnp.full((s,), i, jnp.int32) for i, s in enumerate(sizes)])
        return zero_masked(jnp.concatenate(parts, axis=1), mask), mask, kinds

    def project_text(self, text_tokens: jax.Array, text_mask: jax.Array) -> jax.Array:
        """T projected to d: text_tokens [B, L, d_text], text_mask bool [B, L] -> [B, L, d]."""
        return zero_masked(self.text_ln(self.text_proj(text_tokens)), text_mask)

    def __call__(
        self,
        x: jax.Array,
        mask: jax.Array,
        text: jax.Array,
        text_mask: jax.Array,
    ) -> jax.Array:
        """H = Attn(X, T). x: [B, M, d]; text: [B, L, d], T projected (``project_text``)."""
        for block in self.blocks:
            x = block(x, mask, text, text_mask)
        return zero_masked(self.ln(x), mask)
