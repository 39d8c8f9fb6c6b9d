"""The SpatialVLA-Mamba policy: spatial encoder -> per-step input -> decoder -> heads.

Functional use (DESIGN.md): build once, ``nnx.split`` at the jit boundary,
``nnx.merge`` inside a plain ``jax.jit``::

    graphdef, params = nnx.split(build(cfg, nnx.Rngs(0)))

    @jax.jit
    def act(params, carry, ens, obs, text_tokens, text_mask, gates, prev_action):
        policy = nnx.merge(graphdef, params)
        # action [B, 7] (the mean, or the chunk ensemble), carry, ens, PolicyOut [B]
        return policy.act(carry, ens, obs, text_tokens, text_mask, gates, prev_action)

``Policy.act`` is what every closed-loop actor executes (``init_carry(B)`` and
``init_ensemble(B)`` start it); ``Policy.observe`` (encode + step) gives the action
distribution that beam search samples from.

Training runs ``encode_sequence`` (or ``jax.vmap(policy.encode, 1, 1)``) over
time, then ``forward_sequence`` (parallel scan / full attention).

Observations are any object with attributes rgb [B, H, W, 3], depth [B, H, W, 1],
boxes [B, K, 4], box_mask [B, K], poses [B, K, K, 4], proprio [B, P] (the env's Obs).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from svm_jax.config import PROPRIO_DIM, Config
from svm_jax.models.fusion import Fusion, Gates, modality_masks
from svm_jax.models.geometry import GeometryEncoder, hand_features, pooled_pairs, roi_align
from svm_jax.models.mamba import MambaDecoder
from svm_jax.models.normalize import Normalizer
from svm_jax.models.resnet import DilatedResNet18
from svm_jax.models.transformer import TransformerDecoder
from svm_jax.models.vit import ViT, grid_tokens

COMPONENTS = ("norm", "vit", "resnet", "geometry", "fusion", "decoder", "heads")
"""Top-level submodules of Policy, in data-flow order (used by bench.params)."""

POLICY_OBS = ("rgb", "depth", "boxes", "box_mask", "poses", "hand_poses", "proprio")
"""The observation fields the policy reads: the env's ``tabletop.Obs`` without the
instruction tokens, which reach the policy encoded (``text_tokens``)."""


class PolicyObs(NamedTuple):
    """What the policy observes (leading axes as used: [B], [B, T], [K, T], ...)."""

    rgb: jax.Array  # [..., H, W, 3] in [0, 1]
    depth: jax.Array  # [..., H, W, 1] metres
    boxes: jax.Array  # [..., K, 4] normalised (x_min, y_min, x_max, y_max)
    box_mask: jax.Array  # [..., K]
    poses: jax.Array  # [..., K, K, 4]
    hand_poses: jax.Array  # [..., K, 4]
    proprio: jax.Array  # [..., PROPRIO_DIM]


def policy_obs(obs: Any) -> PolicyObs:
    """The policy's fields of any Obs-like object (the env's Obs carries tokens too)."""
    return obs if isinstance(obs, PolicyObs) else PolicyObs(*(getattr(obs, f) for f in POLICY_OBS))


class PolicyOut(NamedTuple):
    """Gaussian action distribution and value: mean, log_std [..., 7]; value [...];
    with ``model.action_chunk`` H > 1, chunk [..., H - 1, 7]: the mean actions of the
    next H - 1 steps (None when H = 1)."""

    mean: jax.Array
    log_std: jax.Array
    value: jax.Array
    chunk: jax.Array | None = None


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Diagonal Gaussian log-density summed over the last axis: [..., A] -> [...]."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def entropy(log_std: jax.Array) -> jax.Array:
    """Diagonal Gaussian entropy: [..., A] -> [...]."""
    return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)


class Heads(nnx.Module):
    """Decoder output y [..., d] -> PolicyOut (mean, clipped log-std, value, chunk)."""

    def __init__(
        self,
        d: int,
        action_dim: int,
        log_std_init: float,
        lo: float,
        hi: float,
        chunk: int = 1,
        ensemble: float = 0.1,
        *,
        rngs: nnx.Rngs,
    ):
        self.lo, self.hi = lo, hi
        self.action_dim, self.horizon, self.ensemble = action_dim, chunk, ensemble
        self.chunk = (
            nnx.Linear(d, (chunk - 1) * action_dim, kernel_init=nnx.initializers.normal(0.01),
                       rngs=rngs)
            if chunk > 1
            else None
        )  # fmt: skip
        self.mean = nnx.Linear(d, action_dim, kernel_init=nnx.initializers.normal(0.01), rngs=rngs)
        self.log_std = nnx.Linear(
            d,
            action_dim,
            kernel_init=nnx.initializers.zeros,
            bias_init=nnx.initializers.constant(log_std_init),
            rngs=rngs,
        )
        self.value = nnx.Linear(d, 1, rngs=rngs)

    def __call__(self, y: jax.Array) -> PolicyOut:
        log_std = jnp.clip(self.log_std(y), self.lo, self.hi)
        chunk = None
        if self.chunk is not None:
            chunk = self.chunk(y).reshape(*y.shape[:-1], self.horizon - 1, self.action_dim)
        return PolicyOut(self.mean(y), log_std, self.value(y)[..., 0], chunk)


def make_decoder(cfg: Config, rngs: nnx.Rngs) -> MambaDecoder | TransformerDecoder:
    """The decoder named by cfg.model.decoder."""
    m = cfg.model
    if m.decoder == "mamba":
        dt_rank = m.dt_rank or math.ceil(m.d_model / 16)
        return MambaDecoder(
            m.d_model,
            m.decoder_layers,
            m.d_state,
            m.d_conv,
            m.expand,
            dt_rank,
            m.dt_min,
            m.dt_max,
            m.scan_chunk,
            rngs=rngs,
        )
    if m.decoder == "transformer":
        return TransformerDecoder(
            m.d_model, m.decoder_layers, m.tf_heads, m.tf_mlp_ratio, m.max_horizon, rngs=rngs
        )
    raise ValueError(f"unknown decoder {m.decoder!r}; expected 'mamba' or 'transformer'")


class Policy(nnx.Module):
    """SpatialVLA-Mamba: obs + text -> x_t [B, d] -> decoder -> (mean, log_std, value)."""

    def __init__(self, cfg: Config, *, rngs: nnx.Rngs):
        m = cfg.model
        self.action_dim = m.action_dim
        self.use_prev_action = m.prev_action
        self.pointed_pair = m.pointed_pair
        self.grid = cfg.env.image_size // m.vit_patch
        self.vit = ViT(
            cfg.env.image_size,
            m.vit_patch,
            m.vit_width,
            m.vit_depth,
            m.vit_heads,
            m.vit_mlp_ratio,
            rngs=rngs,
        )
        self.resnet = DilatedResNet18(
            m.resnet_width, m.resnet_blocks, m.resnet_output_stride, m.resnet_groups, rngs=rngs
        )
        self.geometry = GeometryEncoder(cfg.env.max_objects, m.geo_hidden, m.d_model, rngs=rngs)
        self.fusion = Fusion(
            d=m.d_model,
            d_rgb=m.vit_width,
            d_depth=self.resnet.out_features,
            d_text=cfg.text.instruction_width,
            grid=self.grid,
            num_layers=m.fusion_layers,
            num_heads=m.fusion_heads,
            mlp_ratio=m.fusion_mlp_ratio,
            proprio_dim=PROPRIO_DIM,
            action_dim=m.action_dim,
            alpha_geo=m.alpha_geo_init,
            pair_tokens=m.pair_tokens,
            pointed_pair=m.pointed_pair,
            rngs=rngs,
        )
        self.decoder = make_decoder(cfg, rngs)
        if m.action_chunk < 1:
            raise ValueError(f"model.action_chunk must be >= 1, got {m.action_chunk}")
        self.heads = Heads(
            m.d_model, m.action_dim, m.log_std_init, m.log_std_min, m.log_std_max,
            m.action_chunk, m.chunk_ensemble, rngs=rngs,
        )  # fmt: skip
        self.norm = Normalizer(PROPRIO_DIM, m.action_dim)  # identity until pretraining sets it

    def heads_out(self, y: jax.Array) -> PolicyOut:
        """The heads on decoder outputs y [..., d], in action units (``norm``'s action
        statistics)."""
        out = self.heads(y)
        mean, log_std, chunk = self.norm.actions_out(out.mean, out.log_std, out.chunk)
        return out._replace(mean=mean, log_std=log_std, chunk=chunk)

    def fused_tokens(
        self, obs: Any, text_tokens: jax.Array, text_mask: jax.Array, gates: Gates
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """H [B, M, d] with M = 2N + K (+ K^2 with ``model.pair_tokens``), its mask bool
        [B, M], token kinds [M] (``fusion.TOKEN_KINDS``), and the projected text [B, L, d].
        ``obs`` in the env's units."""
        text_mask = text_mask > 0.5
        text = self.fusion.project_text(text_tokens, text_mask)
        h, mask, kinds = self._fused_tokens(self.norm.obs(policy_obs(obs)), text, text_mask, gates)
        return h, mask, kinds, text

    def _fused_tokens(self, obs, text, text_mask, gates):
        """H, its mask and kinds from normalised obs and projected text (bool mask)."""
        v_rgb = self.vit(obs.rgb)
        fmap = self.resnet(obs.depth)
        v_depth = grid_tokens(fmap, self.grid)
        e_b, m_b, e_p, m_p = self.geometry(obs.boxes, obs.poses, obs.box_mask, obs.hand_poses)
        b, k = m_b.shape
        masks = modality_masks(gates, m_b, m_p, b)
        roi_rgb = jnp.concatenate(  # the ViT's features and the pixels' own colour
            [roi_align(v_rgb.reshape(b, self.grid, self.grid, -1), obs.boxes),
             roi_align(obs.rgb, obs.boxes)], -1,
        )  # fmt: skip
        roi_depth = roi_align(fmap, obs.boxes)
        pairs = pooled_pairs(e_p, masks[2], k)
        objects = self.fusion.objects(e_b, pairs, roi_rgb, roi_depth, masks[0])
        x, mask, kinds = self.fusion.tokens(v_rgb, v_depth, objects, e_p, masks)
        return self.fusion(x, mask, text, text_mask), mask, kinds

    def encode(
        self,
        obs: Any,
        text_tokens: jax.Array,
        text_mask: jax.Array,
        gates: Gates,
        prev_action: jax.Array | None = None,
        pointers: bool = False,
    ) -> jax.Array | tuple[jax.Array, jax.Array]:
        """One control step's decoder input.

        obs: Obs-like (see module doc); text_tokens: [B, L, d_text]; text_mask: [B, L];
        gates: Gates of [] or [B] arrays; prev_action: [B, 7] (None = zeros).
        Returns x_t: [B, d]; with ``pointers``, (x_t, the object pointers' logits
        [B, POINTERS, K]).
        """
        text_mask = text_mask > 0.5
        text = self.fusion.project_text(text_tokens, text_mask)
        x, logits = self._encode(obs, text, text_mask, gates, prev_action)
        return (x, logits) if pointers else x

    def _encode(self, obs, text, text_mask, gates, prev_action):
        """``encode`` on projected text (bool mask): (x_t, pointer logits)."""
        raw = policy_obs(obs)
        obs = self.norm.obs(raw)
        h, mask, kinds = self._fused_tokens(obs, text, text_mask, gates)
        if prev_action is None or not self.use_prev_action:  # off: the layer sees zeros
            prev_action = jnp.zeros((h.shape[0], self.action_dim), h.dtype)
        else:
            prev_action = self.norm.action(prev_action)
        n, k = 2 * self.grid * self.grid, obs.box_mask.shape[-1]  # H = [rgb | depth | O | P]
        obj_on = mask[:, n : n + k]  # present and not gated off
        geo = hand_features(obs.hand_poses) * obj_on[..., None].astype(h.dtype)
        pair_geo = None
        if self.pointed_pair:  # each pair's pose (j relative to i), in the env's units
            on = obj_on[:, :, None] & obj_on[:, None, :] & ~jnp.eye(k, dtype=bool)
            pair_geo = hand_features(raw.poses) * on[..., None].astype(h.dtype)
        return self.fusion.step_input(
            h, mask, kinds, text, text_mask, obs.proprio, prev_action,
            h[:, n : n + k], obj_on, geo, pair_geo,
        )  # fmt: skip

    def encode_sequence(
        self,
        obs: Any,
        text_tokens: jax.Array,
        text_mask: jax.Array,
        gates: Gates,
        prev_action: jax.Array | None = None,
        pointers: bool = False,
    ) -> jax.Array | tuple[jax.Array, jax.Array]:
        """encode over time in one batch: obs fields [B, T, ...]; prev_action [B, T, 7].

        Text and gates are per episode ([B, L, ...], [] or [B]); the text is projected
        once per episode, not per frame. Returns x: [B, T, d]; with ``pointers``, (x, the
        pointer logits [B, T, POINTERS, K]).
        """
        b, t = obs.proprio.shape[:2]
        flat = lambda a: a.reshape(b * t, *a.shape[2:])
        rep = lambda a: jnp.repeat(a, t, axis=0)
        obs_flat = PolicyObs(*(flat(getattr(obs, f)) for f in POLICY_OBS))
        gates_flat = Gates(*(rep(jnp.broadcast_to(g, (b,))) for g in gates))
        prev = None if prev_action is None else flat(prev_action)
        text_mask = text_mask > 0.5
        text = self.fusion.project_text(text_tokens, text_mask)
        x, logits = self._encode(obs_flat, rep(text), rep(text_mask), gates_flat, prev)
        x = x.reshape(b, t, -1)
        return (x, logits.reshape(b, t, *logits.shape[1:])) if pointers else x

    def forward_sequence(self, x: jax.Array) -> PolicyOut:
        """Parallel decoder (training). x: [B, T, d] -> mean, log_std [B, T, 7]; value [B, T]."""
        return self.heads_out(self.decoder(x))

    def init_carry(self, batch: int) -> Any:
        """Empty decoder state for closed-loop control (Mamba states or KV cache)."""
        return self.decoder.init_carry(batch)

    def step(self, carry: Any, x: jax.Array) -> tuple[Any, PolicyOut]:
        """One control step (recurrent Mamba / KV cache). x: [B, d] -> (carry, PolicyOut [B])."""
        carry, y = self.decoder.step(carry, x)
        return carry, self.heads_out(y)

    def observe(
        self, carry: Any, obs: Any, text_tokens: jax.Array, text_mask: jax.Array,
        gates: Gates, prev_action: jax.Array,
    ) -> tuple[Any, PolicyOut]:  # fmt: skip
        """One control step from an observation: ``encode`` then ``step``. obs: [B, ...];
        text [B, L, d_text], [B, L]; prev_action [B, 7] -> (carry, PolicyOut [B]). Beam
        search samples from the distribution; ``act`` executes its action."""
        return self.step(carry, self.encode(obs, text_tokens, text_mask, gates, prev_action))

    def init_ensemble(self, batch: int) -> Any:
        """``act``'s chunk-ensemble buffers for [B] worlds (``ensemble_carry`` per world;
        () when ``model.action_chunk`` is 1)."""
        e = ensemble_carry(self.heads.horizon, self.heads.action_dim)
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, *a.shape)), e)

    def act(
        self, carry: Any, ens: Any, obs: Any, text_tokens: jax.Array, text_mask: jax.Array,
        gates: Gates, prev_action: jax.Array,
    ) -> tuple[jax.Array, Any, Any, PolicyOut]:  # fmt: skip
        """The action the policy executes at a control step, for [B] worlds: the Gaussian
        mean, or with ``model.action_chunk`` H > 1 the temporal ensemble of the last H
        predictions for the step (``ensemble_step``), clipped to [-1, 1]. Every closed-loop
        actor runs this (the evaluation's and DAgger's ``agent.policy_actor``, CoT-RL's
        prefix rollout). ens: ``init_ensemble(B)`` on the first step.
        Returns (action [B, 7], carry, ens, PolicyOut [B])."""
        carry, out = self.observe(carry, obs, text_tokens, text_mask, gates, prev_action)
        a = out.mean
        if out.chunk is not None:
            pred = jnp.concatenate([out.mean[:, None], out.chunk], axis=1)  # [B, H, 7]
            m = self.heads.ensemble
            a, ens = jax.vmap(lambda p, e: ensemble_step(p, e, m))(pred, ens)
        return jnp.clip(a, -1.0, 1.0), carry, ens, out


def ensemble_carry(h: int, action_dim: int = 7) -> tuple:
    """``ensemble_step``'s initial carry: (weighted sums [h, A], step []); () for h = 1."""
    if h == 1:
        return ()
    return jnp.zeros((h, action_dim)), jnp.zeros((), jnp.int32)


def ensemble_step(pred: jax.Array, carry: tuple, m: float) -> tuple[jax.Array, tuple]:
    """Execute action chunks: pred [h, A] is this step's prediction of the next h actions.

    m >= 0: temporal ensembling (ACT, Zhao et al. 2023): the action is the weighted mean
    of the predictions for this step made by the last h steps, one made i steps before
    the newest weighing exp(m i) (older first, as ACT's exp(-m i) counted from the
    oldest). m < 0: each chunk runs open loop, a new one every h steps. Returns
    (action [A], carry); ``ensemble_carry`` gives the first carry.
    """
    acc, t = carry
    h = acc.shape[0]
    if m < 0:
        acc = jnp.where(t % h == 0, pred, acc)
        return acc[t % h], (acc, t + 1)
    # acc[j]: the sum of the predictions for step t + j, each weighted exp(m * its age)
    acc = jnp.concatenate([acc[1:], jnp.zeros_like(acc[:1])]) * jnp.exp(m) + pred
    age = jnp.arange(h)  # the predictions for step t: ages 0 .. min(t, h - 1)
    w = jnp.sum(jnp.where(age <= t, jnp.exp(m * age), 0.0))
    return acc[0] / w, (acc, t + 1)


def build(cfg: Config, rngs: nnx.Rngs) -> Policy:
    """The policy for a full Config (env sizes, text width and ModelConfig)."""
    return Policy(cfg, rngs=rngs)
