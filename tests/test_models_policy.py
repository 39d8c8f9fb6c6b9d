"""The whole policy (tiny sizes): gates really remove modalities, padded objects are
ignored, recurrent == parallel for both decoders, finite gradients, one vmap over gates."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from svm_jax import pretrain
from svm_jax.config import get_preset, replace
from svm_jax.data import demos
from svm_jax.models import Gates, build, entropy, gaussian_log_prob
from svm_jax.models.policy import PolicyObs
from svm_jax.models.testing import fast_rngs, normal, random_obs, random_text

# The tiny preset, slimmed (1 ViT block, 1 basic block per ResNet stage) to keep
# XLA:CPU compile times of the whole set within budget; every code path is kept.
_TINY = get_preset("tiny")
CFG = replace(_TINY, model=replace(_TINY.model, vit_depth=1, resnet_blocks=(1, 1, 1, 1)))
B, T = 2, 4


pytestmark = pytest.mark.usefixtures("full_precision_matmuls")


@functools.cache
def _split(decoder: str):
    cfg = replace(CFG, model=replace(CFG.model, decoder=decoder))
    return nnx.split(build(cfg, fast_rngs(0)))


@functools.cache
def _encode_fn():
    graphdef, _ = _split("mamba")

    @jax.jit
    def encode(state, obs, tokens, mask, gates, prev_action):
        return nnx.merge(graphdef, state).encode(obs, tokens, mask, gates, prev_action)

    return encode


@pytest.fixture(scope="module")
def inputs():
    obs = random_obs(0, CFG, (B,), n_present=CFG.env.max_objects - 2)
    tokens, mask = random_text(1, CFG, B)
    return obs, tokens, mask, normal(2, (B, 7))


def _encode(inputs, gates, **changes):
    obs, tokens, mask, prev = inputs
    obs = obs._replace(**changes)
    return np.asarray(_encode_fn()(_split("mamba")[1], obs, tokens, mask, gates, prev))


def _other(obs, seed):
    """Different random values for every observation field."""
    return random_obs(seed, CFG, (B,))


def test_encode_shape_and_prev_action_is_off_unless_asked(inputs):
    x = _encode(inputs, Gates.make())
    assert x.shape == (B, CFG.model.d_model) and np.all(np.isfinite(x))
    obs, tokens, mask, prev = inputs
    x2 = _encode_fn()(_split("mamba")[1], obs, tokens, mask, Gates.make(), prev + 1.0)
    np.testing.assert_array_equal(x, x2)  # default: the previous action is not an input
    cfg = replace(CFG, model=replace(CFG.model, prev_action=True))
    g, state = nnx.split(build(cfg, fast_rngs(0)))
    enc = jax.jit(lambda s, p: nnx.merge(g, s).encode(obs, tokens, mask, Gates.make(), p))
    assert not np.allclose(enc(state, prev), enc(state, prev + 1.0))


def test_depth_gate_removes_depth(inputs):
    depth2 = _other(inputs[0], 11).depth
    off = Gates.make(use_depth=0.0)
    np.testing.assert_array_equal(_encode(inputs, off), _encode(inputs, off, depth=depth2))
    on = Gates.make()
    assert not np.allclose(_encode(inputs, on), _encode(inputs, on, depth=depth2))


def test_geometry_gate_removes_boxes_and_poses(inputs):
    o2 = _other(inputs[0], 12)
    off = Gates.make(use_geometry=0.0)
    changed = dict(boxes=o2.boxes, poses=o2.poses, hand_poses=o2.hand_poses, box_mask=o2.box_mask)
    np.testing.assert_array_equal(_encode(inputs, off), _encode(inputs, off, **changed))
    on = Gates.make()
    assert not np.allclose(_encode(inputs, on), _encode(inputs, on, boxes=o2.boxes))
    assert not np.allclose(_encode(inputs, on), _encode(inputs, on, poses=o2.poses))
    assert not np.allclose(_encode(inputs, on), _encode(inputs, on, hand_poses=o2.hand_poses))


def test_rgb_only_removes_depth_and_geometry(inputs):
    o2 = _other(inputs[0], 13)
    g = Gates.make(rgb_only=1.0)
    changed = dict(depth=o2.depth, boxes=o2.boxes, poses=o2.poses, hand_poses=o2.hand_poses,
                   box_mask=o2.box_mask)  # fmt: skip
    np.testing.assert_array_equal(_encode(inputs, g), _encode(inputs, g, **changed))
    assert not np.allclose(_encode(inputs, g), _encode(inputs, g, rgb=o2.rgb))


def test_padded_objects_do_not_affect_output(inputs):
    obs = inputs[0]
    k = CFG.env.max_objects
    pad = obs.box_mask[..., None] < 0.5  # the last two slots are padding
    o2 = _other(obs, 14)
    boxes = jnp.where(pad, o2.boxes, obs.boxes)
    pair_pad = (pad[:, :, None] | pad[:, None, :]).reshape(B, k, k, 1)
    poses = jnp.where(pair_pad, o2.poses, obs.poses)
    hand = jnp.where(pad, o2.hand_poses, obs.hand_poses)
    g = Gates.make()
    changed = dict(boxes=boxes, poses=poses, hand_poses=hand)
    np.testing.assert_array_equal(_encode(inputs, g), _encode(inputs, g, **changed))


def test_padded_text_does_not_affect_output(inputs):
    obs, tokens, mask, prev = inputs
    tokens2 = jnp.where(mask[..., None] > 0, tokens, 5.0)
    a = _encode(inputs, Gates.make())
    b = _encode_fn()(_split("mamba")[1], obs, tokens2, mask, Gates.make(), prev)
    np.testing.assert_array_equal(a, b)


def test_gate_variants_run_under_one_vmap(inputs):
    obs, tokens, mask, prev = inputs
    variants = [
        Gates.make(),
        Gates.make(use_depth=0.0),
        Gates.make(use_geometry=0.0),
        Gates.make(rgb_only=1.0),
    ]
    stacked = jax.tree.map(lambda *g: jnp.stack(g), *variants)
    graphdef, state = _split("mamba")

    @jax.jit
    def sweep(state, gates):
        policy = nnx.merge(graphdef, state)
        enc = lambda g: policy.encode(obs, tokens, mask, g, prev)
        return jax.vmap(enc)(gates)

    xs = np.asarray(sweep(state, stacked))
    assert xs.shape == (4, B, CFG.model.d_model)
    for i, g in enumerate(variants):
        np.testing.assert_allclose(xs[i], _encode(inputs, g), rtol=1e-5, atol=1e-5)
    assert not np.allclose(xs[0], xs[1])


def _sequence_inputs():
    obs = random_obs(5, CFG, (B, T), n_present=3)
    tokens, mask = random_text(6, CFG, B)
    return obs, tokens, mask, normal(7, (B, T, 7))


@pytest.mark.parametrize("decoder", ["mamba", "transformer"])
def test_policy_step_matches_forward_sequence(decoder):
    graphdef, state = _split(decoder)
    x = normal(8, (B, T, CFG.model.d_model))

    @jax.jit
    def both(state, x):
        policy = nnx.merge(graphdef, state)

        def body(carry, x_t):
            return policy.step(carry, x_t)

        _, outs = jax.lax.scan(body, policy.init_carry(B), jnp.swapaxes(x, 0, 1))
        return policy.forward_sequence(x), jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), outs)

    par, rec = both(state, x)
    for p, r in zip(jax.tree.leaves(par), jax.tree.leaves(rec), strict=True):
        assert p.shape == r.shape
        np.testing.assert_allclose(r, p, rtol=1e-4, atol=1e-5)
    assert par.mean.shape == (B, T, 7) and par.value.shape == (B, T)


def test_gradients_are_finite_and_encode_sequence_matches_encode():
    obs, tokens, mask, prev = _sequence_inputs()
    graphdef, state = _split("mamba")
    actions = normal(9, (B, T, 7))
    gates = Gates.make(use_geometry=0.0)

    def loss(state):
        policy = nnx.merge(graphdef, state)
        x = policy.encode_sequence(obs, tokens, mask, gates, prev)
        out = policy.forward_sequence(x)
        mse = jnp.mean(jnp.sum((out.mean - actions) ** 2, -1))
        nll = -jnp.mean(gaussian_log_prob(out.mean, out.log_std, actions))
        return mse + nll + jnp.mean(out.value**2) - 0.01 * jnp.mean(entropy(out.log_std)), x

    grads, x = jax.jit(jax.grad(loss, has_aux=True))(state)
    leaves = jax.tree.leaves(grads)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0
    assert x.shape == (B, T, CFG.model.d_model)
    step2 = PolicyObs(*(a[:, 2] for a in obs))
    x2 = _encode_fn()(state, step2, tokens, mask, gates, prev[:, 2])
    np.testing.assert_allclose(x[:, 2], x2, rtol=1e-4, atol=1e-5)


def test_gaussian_log_prob_and_entropy_match_closed_form():
    rng = np.random.default_rng(0)
    mean, log_std, a = rng.normal(size=(3, 4, 7))
    std = np.exp(log_std)
    ref = np.sum(-0.5 * ((a - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi)), -1)
    np.testing.assert_allclose(gaussian_log_prob(mean, log_std, a), ref, rtol=1e-5)
    np.testing.assert_allclose(
        entropy(log_std), np.sum(0.5 * np.log(2 * np.pi * np.e * std**2), -1), rtol=1e-5
    )


def test_action_chunk_heads_bc_targets_and_the_actor_executing_them():
    """model.action_chunk H: the heads add the next H - 1 mean actions, pretraining fits
    them to the window's later actions, and the actor executes the chunk (open loop here:
    the second step's action is the first step's chunk, whatever it now sees)."""
    from types import SimpleNamespace

    from svm_jax import agent
    from svm_jax.agent import Instructions
    from svm_jax.pretrain import chunk_targets

    heads = lambda h: build(
        replace(CFG, model=replace(CFG.model, action_chunk=h, chunk_ensemble=-1.0)), fast_rngs(0)
    )
    assert heads(1).heads.chunk is None
    a = jnp.arange(2 * 5 * 7, dtype=jnp.float32).reshape(2, 5, 7)
    v = jnp.asarray([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]], jnp.float32)
    target, mask = chunk_targets(a, v, 2)  # steps t + 1, t + 2
    assert target.shape == (2, 5, 2, 7) and mask.shape == (2, 5, 2)
    np.testing.assert_array_equal(target[0, 1], a[0, 2:4])
    np.testing.assert_array_equal(mask[0, 3], [1, 0])  # t + 2 is past the window
    np.testing.assert_array_equal(mask[1, 1], [1, 0])  # t + 2 is past the episode
    target, mask = chunk_targets(a, v, 7)  # a chunk longer than the window
    np.testing.assert_array_equal(mask[0, 0], [1, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(target[0, 0, :4], a[0, 1:])

    policy = heads(3)
    graphdef, params = nnx.split(policy)
    obs = random_obs(3, CFG, (1,))
    tokens, tmask = random_text(4, CFG, 1)
    out = policy.forward_sequence(jnp.ones((2, 4, CFG.model.d_model)))
    assert out.chunk.shape == (2, 4, 2, 7) and out.mean.shape == (2, 4, 7)
    table = Instructions(tokens, tmask, jnp.zeros((1, 4)))
    act, carry = agent.policy_actor(graphdef, params, table)
    state = lambda o: SimpleNamespace(
        obs=jax.tree.map(lambda x: x[0], o), info={"ep": SimpleNamespace(index=jnp.int32(0))}
    )
    step = jax.jit(lambda o, c, k: act(state(o), c, k))
    key = jax.random.key(0)
    a0, carry = step(obs, carry, key)
    dec, o0 = policy.step(policy.init_carry(1), policy.encode(obs, tokens, tmask, Gates.make()))
    np.testing.assert_allclose(a0, jnp.clip(o0.mean[0], -1, 1), rtol=1e-5, atol=1e-6)
    a1, carry = step(random_obs(5, CFG, (1,)), carry, key)
    np.testing.assert_allclose(a1, jnp.clip(o0.chunk[0, 0], -1, 1), rtol=1e-5, atol=1e-6)


def test_pointers_score_present_objects_only_and_their_loss_matches_numpy(inputs):
    obs, tokens, mask, prev = inputs
    g, state = _split("mamba")
    x, logits = nnx.merge(g, state).encode(obs, tokens, mask, Gates.make(), prev, pointers=True)
    k = CFG.env.max_objects
    assert x.shape == (B, CFG.model.d_model) and logits.shape == (B, 2, k)
    absent = np.asarray(obs.box_mask) < 0.5
    assert np.all(np.asarray(logits)[np.broadcast_to(absent[:, None], logits.shape)] == -1e9)
    # the loss over [B, T, P, K] logits: -log softmax at the target, over valid steps and
    # the pointers that have one (-1: none)
    lg = normal(3, (B, T, 2, k))
    objects = jnp.asarray([[1, 0], [4, -1]], jnp.int32)
    valid = jnp.asarray([[1, 1, 1, 0], [1, 1, 0, 0]], jnp.float32)
    ce, acc = pretrain.pointer_loss(lg, objects, valid)
    l64 = np.asarray(lg, np.float64)
    logp = l64 - np.log(np.exp(l64).sum(-1, keepdims=True))
    terms, hits = [], []
    for b in range(B):
        for t in range(T):
            for p in range(2):
                o = int(objects[b, p])
                if valid[b, t] > 0 and o >= 0:
                    terms.append(-logp[b, t, p, o])
                    hits.append(np.argmax(l64[b, t, p]) == o)
    np.testing.assert_allclose(float(ce), np.mean(terms), rtol=1e-5)
    np.testing.assert_allclose(float(acc), np.mean(hits), rtol=1e-6)


def test_target_objects_are_the_specs_moved_object_and_reference():
    meta = {"specs": [{"family": "push", "objects": [3, 1]},
                      {"family": "order_by_size", "objects": [0, 2, 5]},
                      {"chain": [{"family": "stack", "objects": [1, 2]}]}]}  # fmt: skip
    np.testing.assert_array_equal(demos.target_objects(meta), [[3, 1], [-1, -1], [-1, -1]])


def test_grounding_term_scores_the_pointers_of_each_frames_own_instruction(inputs):
    """``BCBatch.ground``: frame f of the window (0, T / F, ...) is encoded with its own
    grounding instruction, and bc_loss's ground_ce is the pointer loss of those logits."""
    g, state = _split("mamba")
    f = pretrain.GROUND_FRAMES
    obs = random_obs(6, CFG, (B, T), n_present=CFG.env.max_objects - 2)
    tokens, mask = random_text(7, CFG, B)
    g_tokens, g_mask = random_text(8, CFG, B * f)
    objects = jnp.asarray(np.random.default_rng(9).integers(0, 4, (B, f, 2)), jnp.int32)
    ground = pretrain.Grounding(
        g_tokens.reshape(B, f, *g_tokens.shape[1:]), g_mask.reshape(B, f, -1), objects
    )
    batch = pretrain.BCBatch(obs, normal(10, (B, T, 7)), jnp.ones((B, T)), tokens, mask,
                             None, ground)  # fmt: skip
    _, m = pretrain.bc_loss(g, state, batch, Gates.make(), 0.1, 1.0)
    policy = nnx.merge(g, state)
    at = np.arange(f) * (T // f)
    ce = []
    for b in range(B):
        for j, t in enumerate(at):
            o = jax.tree.map(lambda a, b=b, t=t: a[b : b + 1, t], obs)
            _, lg = policy.encode(o, ground.tokens[b, j][None], ground.mask[b, j][None],
                                  Gates.make(), pointers=True)  # fmt: skip
            logp = jax.nn.log_softmax(lg[0], -1)
            ce += [-float(logp[p, int(objects[b, j, p])]) for p in range(2)]
    np.testing.assert_allclose(float(m["ground_ce"]), np.mean(ce), rtol=1e-4)


def test_trimmed_text_changes_no_output_and_keeps_the_longest_instruction(inputs):
    from svm_jax.agent import Instructions

    obs, tokens, mask, prev = inputs
    mask = mask.at[1, 3:].set(0.0)  # instruction 1 is shorter; 0 sets the length
    n_valid = int(np.flatnonzero(np.asarray(mask[0])).max()) + 1
    table = Instructions(tokens, mask, jnp.zeros((B, 4)))
    trimmed = pretrain.trim_text(table)
    assert trimmed.tokens.shape[1] == n_valid < tokens.shape[1]
    full = _encode_fn()(_split("mamba")[1], obs, tokens, mask, Gates.make(), prev)
    cut = _encode_fn()(_split("mamba")[1], obs, trimmed.tokens, trimmed.mask, Gates.make(), prev)
    np.testing.assert_allclose(np.asarray(cut), np.asarray(full), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("pair_tokens", [True, False])
def test_pair_tokens_option_sets_the_fused_sequence_and_geometry_gate_removes_poses(
    inputs, pair_tokens
):
    cfg = replace(CFG, model=replace(CFG.model, pair_tokens=pair_tokens))
    policy = build(cfg, fast_rngs(0))
    obs, tokens, mask, prev = inputs
    n, k = 2 * policy.grid**2, cfg.env.max_objects
    h, hmask, kinds, _ = policy.fused_tokens(obs, tokens, mask, Gates.make())
    assert h.shape[1] == n + k + (k * k if pair_tokens else 0) == kinds.shape[0]
    enc = jax.jit(lambda o, g: policy.encode(o, tokens, mask, g, prev))
    moved = obs._replace(poses=_other(obs, 21).poses)
    on, off = Gates.make(), Gates.make(use_geometry=0.0)
    assert not np.allclose(enc(obs, on), enc(moved, on))  # the poses reach x_t ...
    np.testing.assert_array_equal(enc(obs, off), enc(moved, off))  # ... unless gated off


def test_pointed_pair_pools_the_pose_of_b_relative_to_a_and_gates_remove_it(inputs):
    cfg = replace(CFG, model=replace(CFG.model, pointed_pair=True))
    policy = build(cfg, fast_rngs(0))
    obs, tokens, mask, prev = inputs
    enc = jax.jit(lambda o, g: policy.encode(o, tokens, mask, g, prev))
    moved = obs._replace(poses=_other(obs, 22).poses)
    on, off = Gates.make(), Gates.make(use_geometry=0.0)
    assert not np.allclose(enc(obs, on), enc(moved, on))
    np.testing.assert_array_equal(enc(obs, off), enc(moved, off))
    # the step input reads the pairs' features only through w_A(i) w_B(j): every pair
    # holding their pointer-weighted sum gives the same x_t, another value another x_t
    h, hmask, kinds, text = policy.fused_tokens(obs, tokens, mask, on)
    n, k = 2 * policy.grid**2, cfg.env.max_objects
    objects, obj_on = h[:, n : n + k], hmask[:, n : n + k]
    geo = normal(23, (B, k, 8)) * obj_on[..., None]
    pair = normal(24, (B, k, k, 8))
    step = lambda p: policy.fusion.step_input(  # noqa: E731
        h, hmask, kinds, text, mask > 0.5, obs.proprio, prev, objects, obj_on, geo, p
    )
    x, logits = step(pair)
    w = np.asarray(jax.nn.softmax(logits, axis=-1), np.float64)
    ab = np.einsum("bi,bj,bijf->bf", w[:, 0], w[:, 1], np.asarray(pair, np.float64))
    flat = jnp.broadcast_to(jnp.asarray(ab, jnp.float32)[:, None, None], pair.shape)
    np.testing.assert_allclose(np.asarray(step(flat)[0]), np.asarray(x), rtol=1e-4, atol=1e-5)
    assert not np.allclose(np.asarray(step(flat + 1.0)[0]), np.asarray(x))


def test_act_over_worlds_is_each_worlds_temporal_ensemble():
    """Policy.act, the step every closed-loop actor runs, on 2 worlds at once: each world's
    action is the temporal ensemble (``ensemble_step``) of its own predictions, equal to
    acting in that world alone; with action_chunk 1 it is the clipped Gaussian mean."""
    from svm_jax.agent import ensemble_carry, ensemble_step

    cfg = replace(CFG, model=replace(CFG.model, action_chunk=3, chunk_ensemble=0.5))
    policy = build(cfg, fast_rngs(0))
    tokens, tmask = random_text(4, cfg, 2)
    g, prev = Gates.make(), jnp.zeros((2, 7))
    carry, ens = policy.init_carry(2), policy.init_ensemble(2)
    solo = [(policy.init_carry(1), ensemble_carry(3)) for _ in range(2)]
    for t in range(3):
        obs = random_obs(10 + t, cfg, (2,))
        a, carry, ens, out = policy.act(carry, ens, obs, tokens, tmask, g, prev)
        assert a.shape == (2, 7) and float(jnp.abs(a).max()) <= 1.0
        for w in range(2):
            one = jax.tree.map(lambda x, w=w: x[w : w + 1], obs)
            dec, o = policy.observe(solo[w][0], one, tokens[w : w + 1], tmask[w : w + 1], g,
                                    prev[w : w + 1])  # fmt: skip
            pred = jnp.concatenate([o.mean, o.chunk[0]], axis=0)
            want, e = ensemble_step(pred, solo[w][1], 0.5)
            solo[w] = (dec, e)
            np.testing.assert_allclose(a[w], jnp.clip(want, -1, 1), rtol=1e-4, atol=1e-5)
        prev = a
    plain = build(CFG, fast_rngs(0))
    obs = random_obs(20, CFG, (2,))
    a, _, ens1, out = plain.act(plain.init_carry(2), plain.init_ensemble(2), obs, tokens,
                                tmask, g, jnp.zeros((2, 7)))  # fmt: skip
    assert ens1 == ()
    np.testing.assert_array_equal(a, jnp.clip(out.mean, -1, 1))
