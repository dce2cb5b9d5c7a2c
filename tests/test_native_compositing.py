"""Compositing in one C++ op (native/compositing.cc) against rendering/compositing.py's
TF path and a float64 definition, on ordinary and stiff packed samples."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf import native
from cheaper_nerf_tf.rendering import compositing

pytestmark = pytest.mark.skipif(not native.available(),
                                reason=f"C++ ops unavailable: {native.why_not()}")
KEYS = ("rgb", "depth", "disp", "acc", "weights")


def packed(rays, max_per_ray, seed, sigma_range=(-2, 2)):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, max_per_ray + 1, rays)
    ids = np.repeat(np.arange(rays), counts).astype(np.int32)
    k = len(ids)
    return (rng.random((k, 3)), 10.0 ** rng.uniform(*sigma_range, k), rng.random(k) * 4 + 2,
            rng.uniform(0, 0.05, k), ids)


def run(rgb, sigma, t, deltas, ids, rays, kernel, dtype=np.float32):
    """render_packed's outputs and the gradients of a loss that uses every output."""
    args = [tf.constant(np.asarray(x, dtype)) for x in (rgb, sigma, t, deltas)]
    background = tf.constant([0.2, 0.5, 1.0], dtype)
    with tf.GradientTape() as tape:
        tape.watch(args)
        out = compositing.render_packed(*args, ids, rays, background, kernel=kernel)
        loss = (tf.reduce_sum((out["rgb"] - 0.3) ** 2) + 0.1 * tf.reduce_sum(out["depth"])
                + tf.reduce_sum(out["disp"]) + tf.reduce_sum(out["acc"])
                + tf.reduce_sum(out["weights"] ** 2))
    return ({k: out[k].numpy() for k in KEYS}, [g.numpy() for g in tape.gradient(loss, args)])


def test_the_op_equals_the_tf_path_forward_and_backward():
    rgb, sigma, t, deltas, ids = packed(1024, 24, seed=0)
    (got, d_got), (want, d_want) = (run(rgb, sigma, t, deltas, ids, 1024, k)
                                    for k in ("native", "tf"))
    for k in KEYS:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-7, err_msg=k)
    # d_tau = G T exp(-tau) - sum_{i>k} G_i w_i cancels: both paths carry float32 error
    # there (one sample of 12660 differs by 1e-3 relative; float64 says the op is closer)
    for name, a, b in zip(("rgb", "sigma", "t", "deltas"), d_got, d_want):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * np.abs(b).max(), err_msg=name)


def float64_by_ray(rgb, sigma, t, deltas, ids, rays):
    """The definition: the TF path in float64 on one ray at a time."""
    outs = {k: [] for k in KEYS}
    grads = [np.zeros(np.shape(x)) for x in (rgb, sigma, t, deltas)]
    for r in range(rays):
        sel = np.flatnonzero(ids == r)
        o, g = run(rgb[sel], sigma[sel], t[sel], deltas[sel], np.zeros(len(sel), np.int32), 1,
                   "tf", np.float64)
        for k in KEYS:
            outs[k].append(o[k] if k == "weights" else o[k][0])
        for full, part in zip(grads, g):
            full[sel] = part
    return ({k: np.concatenate(v) if k == "weights" else np.stack(v) for k, v in outs.items()},
            grads)


@pytest.mark.parametrize("sigma_value", [0.0, 1e-10, 1e-3, 1.0, 1e3, 1e10, 1e30, np.inf])
def test_stiff_densities_empty_and_one_sample_rays_match_float64(sigma_value):
    # ray 0 empty, ray 1 one sample, ray 2 one sample with a huge delta, rays 3-5 many
    # samples of the stiff density among ordinary ones, ray 6 empty at the end
    rng = np.random.default_rng(1)
    counts = [0, 1, 1, 5, 12, 30, 0]
    ids = np.repeat(np.arange(len(counts)), counts).astype(np.int32)
    k = len(ids)
    sigma = 10.0 ** rng.uniform(-1, 1, k)
    sigma[rng.random(k) < 0.5] = sigma_value
    sigma[0] = sigma_value
    deltas = rng.uniform(0, 0.05, k)
    deltas[1] = 1e10
    deltas[rng.random(k) < 0.1] = 0.0
    rgb, t = rng.random((k, 3)), rng.random(k) * 4 + 2
    got, d_got = run(rgb, sigma, t, deltas, ids, len(counts), "native")
    want, d_want = float64_by_ray(rgb, sigma, t, deltas, ids, len(counts))
    for key in KEYS:
        assert np.isfinite(got[key]).all(), key
        np.testing.assert_allclose(got[key], want[key], rtol=1e-5, atol=1e-6, err_msg=key)
    assert got["acc"][0] == 0 and got["acc"][-1] == 0  # empty rays: the background
    np.testing.assert_allclose(got["rgb"][0], [0.2, 0.5, 1.0])
    for name, a, b in zip(("rgb", "sigma", "t", "deltas"), d_got, d_want):
        assert np.isfinite(a).all(), name
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * max(1.0, np.abs(b).max()),
                                   err_msg=name)


def test_a_nan_density_stays_in_its_own_ray():
    rgb, sigma, t, deltas, ids = packed(8, 6, seed=2)
    first = np.flatnonzero(ids == ids[0])
    sigma[first[-1]] = np.nan
    got, _ = run(rgb, sigma, t, deltas, ids, 8, "native")
    assert np.isnan(got["acc"][ids[0]])
    assert np.isfinite(np.delete(got["acc"], ids[0])).all()


def test_unsorted_or_out_of_range_ray_ids_are_refused_in_one_line():
    rgb, sigma, t, deltas = (tf.zeros([3, 3]), tf.ones([3]), tf.zeros([3]), tf.ones([3]))
    with pytest.raises(tf.errors.InvalidArgumentError, match="ray_ids must be sorted"):
        native.composite(rgb, sigma, t, deltas, [1, 0, 1], 2)
    with pytest.raises(tf.errors.InvalidArgumentError, match=r"outside \[0, num_rays = 2\)"):
        native.composite(rgb, sigma, t, deltas, [0, 1, 2], 2)
    with pytest.raises(TypeError, match="sigma must be float32"):
        native.composite(rgb, tf.ones([3], tf.float64), t, deltas, [0, 0, 1], 2)


def test_float64_samples_take_the_tf_path_under_auto():
    rgb, sigma, t, deltas, ids = packed(16, 8, seed=3)
    got, _ = run(rgb, sigma, t, deltas, ids, 16, "auto", np.float64)
    assert got["rgb"].dtype == np.float64
