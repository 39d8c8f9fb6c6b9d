"""Mamba (S6) decoder: selective scan, Mamba block, residual RMSNorm stack.

The block follows mamba-ssm's ``Mamba`` (mamba_simple.py): in_proj -> (x, z);
causal depthwise conv + SiLU on x; x_proj -> (dt, B, C) with dt through a
low-rank dt_proj and softplus; selective scan with A = -exp(A_log); output gated
by SiLU(z); out_proj. Layers are ``x + Mamba(RMSNorm(x))`` with a final RMSNorm.

Two modes share one set of weights:

* parallel (training): ``__call__(x [B, T, d])`` runs the scan with
  ``jax.lax.associative_scan`` over time (optionally in chunks of ``scan_chunk``
  steps, carried by a ``lax.scan``, to bound memory at long horizons);
* recurrent (control): ``step(carry, x_t [B, d])`` carries, per layer,
  (conv state [B, d_conv - 1, d_inner], ssm state [B, d_inner, N]) and costs O(1)
  per control step.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx


def selective_scan(
    u: jax.Array, delta: jax.Array, A: jax.Array, B: jax.Array, C: jax.Array, D: jax.Array
) -> jax.Array:
    """Selective scan with mamba-ssm's reference semantics, channels-last layout.

    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * u_t,  y_t = C_t . h_t + D * u_t,
    with h_0 = 0 and delta already positive.

    u, delta: [batch, L, D]; A: [D, N]; B, C: [batch, L, N]; D: [D]. Returns y [batch, L, D].
    Memory is O(batch * L * D * N) (the states are materialised for the parallel scan).
    """

    def combine(x, y):
        (a_i, b_i), (a_j, b_j) = x, y
        return a_j * a_i, a_j * b_i + b_j

    a = jnp.exp(delta[..., None] * A)  # [b, L, D, N]
    bu = (delta * u)[..., None] * B[:, :, None, :]  # [b, L, D, N]
    _, h = jax.lax.associative_scan(combine, (a, bu), axis=1)
    return jnp.einsum("bldn,bln->bld", h, C) + D * u


def selective_scan_chunked(
    u: jax.Array,
    delta: jax.Array,
    A: jax.Array,
    B: jax.Array,
    C: jax.Array,
    D: jax.Array,
    chunk: int,
) -> jax.Array:
    """``selective_scan`` in chunks of ``chunk`` steps: an associative scan inside each
    chunk, a ``lax.scan`` carrying h across chunks. Same result; memory
    O(batch * chunk * D * N) instead of O(batch * L * D * N). Shapes as selective_scan.
    """
    b, length, d = u.shape
    n_chunks = -(-length // chunk)
    pad = n_chunks * chunk - length  # delta = 0 on padding: h passes through unchanged

    def chunks(x):
        x = jnp.pad(x, ((0, 0), (0, pad)) + ((0, 0),) * (x.ndim - 2))
        return jnp.swapaxes(x.reshape(b, n_chunks, chunk, *x.shape[2:]), 0, 1)

    def combine(x, y):
        (a_i, b_i), (a_j, b_j) = x, y
        return a_j * a_i, a_j * b_i + b_j

    def chunk_body(h0, xs):
        u_c, dl_c, b_c, c_c = xs
        a = jnp.exp(dl_c[..., None] * A)
        bu = (dl_c * u_c)[..., None] * b_c[:, :, None, :]
        a_cum, h = jax.lax.associative_scan(combine, (a, bu), axis=1)
        h = h + a_cum * h0[:, None]
        return h[:, -1], jnp.einsum("bldn,bln->bld", h, c_c) + D * u_c

    h0 = jnp.zeros((b, d, A.shape[1]), u.dtype)
    _, y = jax.lax.scan(chunk_body, h0, tuple(chunks(x) for x in (u, delta, B, C)))
    return jnp.swapaxes(y, 0, 1).reshape(b, n_chunks * chunk, d)[:, :length]


def selective_scan_step(
    h: jax.Array,
    u: jax.Array,
    delta: jax.Array,
    A: jax.Array,
    B: jax.Array,
    C: jax.Array,
    D: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """One step of the recurrence. h: [b, D, N]; u, delta: [b, D]; B, C: [b, N].

    Returns (h_t [b, D, N], y_t [b, D]).
    """
    h = jnp.exp(delta[..., None] * A) * h + (delta * u)[..., None] * B[:, None, :]
    return h, jnp.einsum("bdn,bn->bd", h, C) + D * u


class MambaState(NamedTuple):
    """Recurrent state of one Mamba block."""

    conv: jax.Array  # [B, d_conv - 1, d_inner]: the last inputs of the causal conv
    ssm: jax.Array  # [B, d_inner, N]


def _dt_bias_init(key: jax.Array, d_inner: int, dt_min: float, dt_max: float) -> jax.Array:
    """softplus^{-1}(dt) with dt log-uniform in [dt_min, dt_max] (mamba-ssm's init)."""
    u = jax.random.uniform(key, (d_inner,))
    dt = jnp.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
    dt = jnp.maximum(dt, 1e-4)
    return dt + jnp.log(-jnp.expm1(-dt))


class MambaBlock(nnx.Module):
    """The S6 mixer: [B, T, d] -> [B, T, d]."""

    def __init__(
        self,
        d_model: int,
        d_state: int,
        d_conv: int,
        expand: int,
        dt_rank: int,
        dt_min: float,
        dt_max: float,
        scan_chunk: int = 0,
        *,
        rngs: nnx.Rngs,
    ):
        d_inner = expand * d_model
        self.scan_chunk = scan_chunk
        self.d_inner, self.d_state, self.d_conv, self.dt_rank = d_inner, d_state, d_conv, dt_rank
        self.in_proj = nnx.Linear(d_model, 2 * d_inner, use_bias=False, rngs=rngs)
        bound = 1.0 / math.sqrt(d_conv)
        self.conv_w = nnx.Param(
            jax.random.uniform(rngs.params(), (d_conv, d_inner), minval=-bound, maxval=bound)
        )
        self.conv_b = nnx.Param(jnp.zeros((d_inner,)))
        self.x_proj = nnx.Linear(d_inner, dt_rank + 2 * d_state, use_bias=False, rngs=rngs)
        std = dt_rank**-0.5
        self.dt_proj = nnx.Linear(
            dt_rank,
            d_inner,
            kernel_init=lambda k, s, dtype=jnp.float32: jax.random.uniform(k, s, dtype, -std, std),
            bias_init=lambda k, s, dtype=jnp.float32: _dt_bias_init(k, s[0], dt_min, dt_max),
            rngs=rngs,
        )
        a = jnp.broadcast_to(jnp.arange(1, d_state + 1, dtype=jnp.float32), (d_inner, d_state))
        self.A_log = nnx.Param(jnp.log(a))
        self.D = nnx.Param(jnp.ones((d_inner,)))
        self.out_proj = nnx.Linear(d_inner, d_model, use_bias=False, rngs=rngs)

    def _ssm_params(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """x: [..., d_inner] -> delta [..., d_inner], B [..., N], C [..., N]."""
        dbc = self.x_proj(x)
        dt, b, c = jnp.split(dbc, [self.dt_rank, self.dt_rank + self.d_state], axis=-1)
        return jax.nn.softplus(self.dt_proj(dt)), b, c

    def _conv(self, window: jax.Array) -> jax.Array:
        """window: [..., d_conv, d_inner] (oldest first) -> [..., d_inner]."""
        return jnp.sum(window * self.conv_w[...], axis=-2) + self.conv_b[...]

    def __call__(self, x: jax.Array) -> jax.Array:
        """Parallel mode. x: [B, T, d] -> [B, T, d]."""
        t = x.shape[1]
        xi, z = jnp.split(self.in_proj(x), 2, axis=-1)
        pad = jnp.pad(xi, ((0, 0), (self.d_conv - 1, 0), (0, 0)))
        w = self.conv_w[...]
        conv = sum(pad[:, k : k + t] * w[k] for k in range(self.d_conv)) + self.conv_b[...]
        xc = jax.nn.silu(conv)
        delta, b, c = self._ssm_params(xc)
        A = -jnp.exp(self.A_log[...])
        if 0 < self.scan_chunk < t:
            y = selective_scan_chunked(xc, delta, A, b, c, self.D[...], self.scan_chunk)
        else:
            y = selective_scan(xc, delta, A, b, c, self.D[...])
        return self.out_proj(y * jax.nn.silu(z))

    def init_state(self, batch: int) -> MambaState:
        """Zero state: conv [batch, d_conv - 1, d_inner], ssm [batch, d_inner, N]."""
        return MambaState(
            jnp.zeros((batch, self.d_conv - 1, self.d_inner)),
            jnp.zeros((batch, self.d_inner, self.d_state)),
        )

    def step(self, state: MambaState, x: jax.Array) -> tuple[MambaState, jax.Array]:
        """Recurrent mode. x: [B, d] -> (state, y [B, d])."""
        xi, z = jnp.split(self.in_proj(x), 2, axis=-1)
        window = jnp.concatenate([state.conv, xi[:, None]], axis=1)
        xc = jax.nn.silu(self._conv(window))
        delta, b, c = self._ssm_params(xc)
        A = -jnp.exp(self.A_log[...])
        h, y = selective_scan_step(state.ssm, xc, delta, A, b, c, self.D[...])
        return MambaState(window[:, 1:], h), self.out_proj(y * jax.nn.silu(z))


class MambaDecoder(nnx.Module):
    """Stack of residual RMSNorm Mamba layers: x_{1:T} [B, T, d] -> y_{1:T} [B, T, d]."""

    def __init__(
        self,
        d_model: int,
        num_layers: int,
        d_state: int,
        d_conv: int,
        expand: int,
        dt_rank: int,
        dt_min: float,
        dt_max: float,
        scan_chunk: int = 0,
        *,
        rngs: nnx.Rngs,
    ):
        self.norms = nnx.List(
            [nnx.RMSNorm(d_model, epsilon=1e-5, rngs=rngs) for _ in range(num_layers)]
        )
        self.blocks = nnx.List(
            [
                MambaBlock(
                    d_model,
                    d_state,
                    d_conv,
                    expand,
                    dt_rank,
                    dt_min,
                    dt_max,
                    scan_chunk,
                    rngs=rngs,
                )
                for _ in range(num_layers)
            ]
        )
        self.norm_f = nnx.RMSNorm(d_model, epsilon=1e-5, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Parallel mode over the whole sequence. x: [B, T, d] -> [B, T, d]."""
        for norm, block in zip(self.norms, self.blocks, strict=True):
            x = x + block(norm(x))
        return self.norm_f(x)

    def init_carry(self, batch: int) -> tuple[MambaState, ...]:
        """One zero MambaState per layer."""
        return tuple(block.init_state(batch) for block in self.blocks)

    def step(
        self, carry: tuple[MambaState, ...], x: jax.Array
    ) -> tuple[tuple[MambaState, ...], jax.Array]:
        """Recurrent mode, one control step. x: [B, d] -> (carry, y [B, d])."""
        new = []
        for norm, block, state in zip(self.norms, self.blocks, carry, strict=True):
            state, y = block.step(state, norm(x))
            x = x + y
            new.append(state)
        return tuple(new), self.norm_f(x)
