"""The policy's inputs. Normalisation statistics: against float64 NumPy, applied inside
the policy exactly as (x - mean) / std on inputs and mean + std * y on actions, frozen by
every optimiser. Object tokens: RoIAlign against SciPy's bilinear sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from svm_jax import pretrain
from svm_jax.config import PROPRIO_DIM, get_preset, replace
from svm_jax.cotrl import ppo
from svm_jax.models import Gates, build, geometry, normalize
from svm_jax.models.testing import fast_rngs, random_obs, random_text

_TINY = get_preset("tiny")
CFG = replace(_TINY, model=replace(_TINY.model, vit_depth=1, resnet_blocks=(1, 1, 1, 1)))
pytestmark = pytest.mark.usefixtures("full_precision_matmuls")


def _demos(seed=0, n=3, t=5, k=3, hw=4):
    r = np.random.default_rng(seed)
    box_mask = np.zeros((n, t, k), np.float32)
    box_mask[:, :, :2] = 1  # two objects present, the third a padded slot
    return {
        "rgb": r.integers(0, 256, (n, t, hw, hw, 3)).astype(np.uint8),
        "depth": r.uniform(0.3, 3.0, (n, t, hw, hw, 1)).astype(np.float16),
        "box_mask": box_mask,
        "poses": r.normal(2.0, 3.0, (n, t, k, k, 4)).astype(np.float32),
        "proprio": r.normal(1.0, 0.1, (n, t, PROPRIO_DIM)).astype(np.float32),
        "actions": r.uniform(-1, 1, (n, t, 7)).astype(np.float32),
        "valid": (np.arange(t)[None] < np.array([[5], [3], [4]])).astype(np.float32),
        "success": np.array([1.0, 1.0, 0.0]),
    }


def test_statistics_match_float64_numpy_over_valid_steps_of_successful_episodes_and_pairs():
    d = _demos()
    s = normalize.statistics(d)
    v = (d["valid"] > 0) & (d["success"] > 0)[:, None]  # episode 2 failed: left out
    ref = lambda x: (x.astype(np.float64).mean(0), x.astype(np.float64).std(0))
    for f, x in (("proprio", d["proprio"][v]), ("action", d["actions"][v]),
                 ("rgb", d["rgb"][v].reshape(-1, 3) / 255.0),
                 ("depth", d["depth"][v].reshape(-1, 1)),
                 ("poses", np.concatenate([d["poses"][v][:, 0, 1], d["poses"][v][:, 1, 0]])),
                 ):  # fmt: skip
        m, sd = ref(x)
        np.testing.assert_allclose(s[f]["mean"], m, rtol=1e-6, atol=1e-7, err_msg=f)
        np.testing.assert_allclose(s[f]["std"], np.maximum(sd, normalize.STD_FLOOR), rtol=1e-5)
    d["actions"][..., 6] = 1.0  # a gripper that never moved: centred, not divided by 0
    assert normalize.statistics(d)["action"]["std"][6] == normalize.STD_FLOOR


def _stats(seed):
    r = np.random.default_rng(seed)
    dims = {"rgb": 3, "depth": 1, "poses": 4, "proprio": PROPRIO_DIM, "action": 7}
    return {f: {"mean": r.normal(0, 1, n).tolist(), "std": r.uniform(0.2, 3, n).tolist()}
            for f, n in dims.items()}  # fmt: skip


def test_the_policy_normalises_inputs_and_denormalises_actions():
    cfg = replace(CFG, model=replace(CFG.model, prev_action=True))  # its input normalised too
    g, p0 = nnx.split(build(cfg, fast_rngs(0)))
    stats = _stats(1)
    p1 = normalize.with_statistics(p0, stats)
    obs = random_obs(0, CFG, (2,), n_present=2)
    tokens, mask = random_text(0, CFG, 2)
    prev = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (2, 7)), jnp.float32)
    a = {f: (np.asarray(stats[f]["mean"], np.float32), np.asarray(stats[f]["std"], np.float32))
         for f in stats}  # fmt: skip
    z = lambda f, x: (x - a[f][0]) / a[f][1]
    pre = obs._replace(rgb=z("rgb", obs.rgb), depth=z("depth", obs.depth),
                       poses=z("poses", obs.poses), proprio=z("proprio", obs.proprio))  # fmt: skip

    def run(p, o, pr):
        pol = nnx.merge(g, p)
        x = pol.encode(o, tokens, mask, Gates.make(), pr)
        return pol.step(pol.init_carry(2), x)[1]

    out1 = run(p1, obs, prev)
    out0 = run(p0, pre, z("action", prev))
    np.testing.assert_allclose(out1.mean, a["action"][0] + a["action"][1] * out0.mean, atol=2e-5)
    np.testing.assert_allclose(out1.log_std, out0.log_std + np.log(a["action"][1]), atol=1e-5)
    np.testing.assert_allclose(out1.value, out0.value, atol=2e-5)
    assert not np.allclose(out1.mean, out0.mean, atol=1e-3)  # the statistics did something
    grads = jax.grad(lambda p: jnp.sum(run(p, obs, prev).mean))(p1)  # no gradient reaches them
    assert all(float(jnp.abs(x).max()) == 0 for x in jax.tree.leaves(grads["norm"]))
    assert float(jnp.abs(grads["heads"]["mean"]["kernel"][...]).max()) > 0
    with pytest.raises(ValueError, match=r"normalisation proprio\.mean"):
        normalize.with_statistics(p0, {**stats, "proprio": {"mean": [0.0], "std": [1.0]}})


@pytest.mark.parametrize("which", ["pretrain", "ppo"])
def test_optimisers_leave_the_statistics_alone_and_decay_the_weights(which):
    _, p = nnx.split(build(CFG, fast_rngs(0)))
    p = normalize.with_statistics(p, _stats(3))
    cfg = replace(CFG, cotrl=replace(CFG.cotrl, weight_decay=0.5))  # visible in float32
    tx = pretrain.make_optimizer(cfg) if which == "pretrain" else ppo.make_optimizer(cfg.cotrl)
    zero = jax.tree.map(jnp.zeros_like, p)  # what stop_gradient gives them
    upd, _ = tx.update(zero, tx.init(p), p)
    new = optax.apply_updates(p, upd)
    for f in normalize.FIELDS:
        for k in ("mean", "std"):
            np.testing.assert_array_equal(new["norm"][f][k][...], p["norm"][f][k][...])
    w = p["heads"]["value"]["kernel"][...]
    assert not np.array_equal(new["heads"]["value"]["kernel"][...], w)  # decayed


def test_saved_statistics_load_and_a_missing_file_is_named(tmp_path):
    s = _stats(4)
    normalize.save(tmp_path / "n.json", s)
    assert normalize.load(tmp_path / "n.json") == s
    with pytest.raises(FileNotFoundError, match="nope.json"):
        normalize.load(tmp_path / "nope.json")


def test_roi_align_matches_scipy_bilinear_sampling_and_pooled_pairs_average_present_ones():
    from scipy import ndimage

    from svm_jax.models.geometry import pooled_pairs, roi_align

    r = np.random.default_rng(5)
    fmap = r.normal(size=(2, 6, 5, 3))
    lo = r.uniform(0, 0.6, (2, 4, 2))
    boxes = np.concatenate([lo, lo + r.uniform(0.05, 0.4, (2, 4, 2))], -1)
    boxes[0, 0] = [0.0, 0.0, 1.0, 1.0]  # the whole image: samples clamp at the edges
    got = np.asarray(roi_align(jnp.asarray(fmap, jnp.float32), jnp.asarray(boxes, jnp.float32), 3))
    t = (np.arange(3) + 0.5) / 3
    for b in range(2):
        for k in range(4):
            x0, y0, x1, y1 = boxes[b, k]
            ys, xs = np.meshgrid(y0 + t * (y1 - y0), x0 + t * (x1 - x0), indexing="ij")
            coords = [ys.ravel() * 6 - 0.5, xs.ravel() * 5 - 0.5]  # pixel-centre convention
            want = [ndimage.map_coordinates(fmap[b, :, :, c], coords, order=1, mode="nearest")
                    .mean() for c in range(3)]  # fmt: skip
            np.testing.assert_allclose(got[b, k], want, atol=1e-5, err_msg=f"box {b},{k}")
    e = r.normal(size=(1, 9, 2))
    m = np.ones((1, 3, 3)) * (1 - np.eye(3))
    m[0, :, 2] = m[0, 2, :] = 0  # object 2 absent
    out = np.asarray(pooled_pairs(jnp.asarray(e), jnp.asarray(m.reshape(1, 9)), 3))
    np.testing.assert_allclose(out[0, 0], e[0, 1], atol=1e-6)  # (0, 1) is object 0's only pair
    np.testing.assert_allclose(out[0, 2], 0.0)


def test_hand_features_resolve_the_near_field_and_wrap_the_yaw():
    hp = np.array([[0.01, -0.3, 0.0, np.pi], [0.0, 0.002, -0.05, -np.pi / 2]], np.float32)
    f = np.asarray(geometry.hand_features(jnp.asarray(hp)))
    off = hp[:, :3].astype(np.float64)
    ref = np.concatenate(
        [off / geometry.HAND_SCALE, np.tanh(off / geometry.HAND_NEAR),
         np.sin(hp[:, 3:]), np.cos(hp[:, 3:])], -1,
    )  # fmt: skip
    np.testing.assert_allclose(f, ref, atol=1e-6)
    assert f[1, 4] > 0.09  # 2 mm is a tenth of the near field's range, 1 % of the linear one


def test_the_bc_nll_is_the_gaussian_one_inside_its_bound_and_trains_the_log_std_head_only():
    r = np.random.default_rng(0)
    mean, log_std = r.normal(size=(4, 7)), r.uniform(-3, 0, (4, 7))
    action = mean + r.normal(size=(4, 7)) * np.exp(log_std)  # |z| < 10
    want = 0.5 * ((action - mean) / np.exp(log_std)) ** 2 + log_std + 0.5 * np.log(2 * np.pi)
    got = pretrain.bounded_nll(*(jnp.asarray(x, jnp.float32) for x in (mean, log_std, action)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # a label 1e4 standard deviations off (DAgger on a component the demonstrations never
    # vary): the gradient in log-std stays bounded by its clip, where the exact one is 1e8
    far = jax.grad(lambda s: pretrain.bounded_nll(jnp.zeros(()), s, jnp.ones(())))(jnp.log(1e-4))
    assert abs(float(far)) <= 1.0 + 1e-6

    g, params = nnx.split(build(CFG, fast_rngs(0)))
    b, t = 2, 3
    obs = random_obs(1, CFG, (b, t), n_present=2)
    tokens, mask = random_text(1, CFG, b)
    acts = jnp.asarray(r.uniform(-1, 1, (b, t, 7)), jnp.float32)
    batch = pretrain.BCBatch(obs, acts, jnp.ones((b, t)), tokens, mask)
    mse_w = lambda w: lambda p: pretrain.bc_loss(g, p, batch, Gates.make(), w)[0]
    grad_nll = jax.tree.map(
        lambda x, y: x - y, jax.grad(mse_w(1.0))(params), jax.grad(mse_w(0.0))(params)
    )  # the NLL's own gradient
    flat = nnx.to_flat_state(grad_nll)
    moved = {".".join(map(str, k)) for k, v in flat if float(jnp.abs(v[...]).max()) > 0}
    assert moved and all(k.startswith("heads.log_std") for k in moved), sorted(moved)
