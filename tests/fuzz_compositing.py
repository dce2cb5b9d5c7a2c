"""The compositing op fuzzed (run by tests/native_fuzz.py composite): packed samples with
empty and one-sample rays, densities from 1e-10 to inf and NaN, deltas from 0 to 1e10,
and ray ids that are unsorted or out of range; each case is refused with an error
naming the input, or equals the float64 definition (the TF path on one ray at a time)
forward and backward."""

import numpy as np
import tensorflow as tf
from fuzz_common import EXAMPLES, REFUSED, say
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cheaper_nerf_tf import native
from cheaper_nerf_tf.rendering import compositing

STIFF = [0.0, 1e-10, 1e-3, 1.0, 1e3, 1e10, 1e30, np.inf, np.nan]


@st.composite
def packed_cases(draw):
    """Packed samples: empty rays, one-sample rays, densities 1e-10 to inf and NaN,
    deltas from 0 to 1e10; sometimes ray ids that are unsorted or out of range."""
    rays = draw(st.integers(0, 40))
    counts = np.array(draw(st.lists(st.integers(0, 9), min_size=rays, max_size=rays)), int)
    ids = np.repeat(np.arange(rays), counts).astype(np.int32)
    k = len(ids)
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    sigma = np.where(rng.random(k) < 0.3, rng.choice(STIFF, k),
                     10.0 ** rng.uniform(-10, 10, k)).astype(np.float32)
    deltas = np.where(rng.random(k) < 0.2, rng.choice([0.0, 1e-8, 1e10], k),
                      rng.uniform(0, 0.2, k)).astype(np.float32)
    breakage = draw(st.sampled_from(["none"] * 6 + ["unsorted", "range", "negative"]))
    if breakage == "unsorted" and k > 1 and ids[0] != ids[-1]:
        ids = ids[::-1].copy()
    elif breakage == "range" and k:
        ids[-1] = rays
    elif breakage == "negative":
        rays = -1
    return (rng.random((k, 3)).astype(np.float32), sigma, rng.random(k).astype(np.float32),
            deltas, ids, rays, breakage)


def composite_run(rgb, sigma, t, deltas, ids, rays, kernel, dtype=np.float32):
    """render_packed's outputs and the gradients of one fixed loss of all four inputs."""
    args = [tf.constant(np.asarray(x, dtype)) for x in (rgb, sigma, t, deltas)]
    outs, grads = _run(*args, tf.constant(ids, tf.int32), rays, kernel)
    return [o.numpy() for o in outs], [g.numpy() for g in grads]


def _run(rgb, sigma, t, deltas, ids, rays, kernel):
    with tf.GradientTape() as tape:
        tape.watch([rgb, sigma, t, deltas])
        o = compositing.render_packed(rgb, sigma, t, deltas, ids, rays,
                                      tf.zeros(3, rgb.dtype), kernel=kernel)
        loss = (tf.reduce_sum(o["rgb"] * tf.constant([1.0, -2.0, 0.5], rgb.dtype))
                + tf.reduce_sum(o["depth"]) + tf.reduce_sum(o["acc"] ** 2)
                + tf.reduce_sum(o["weights"] * 0.3))
    return ([o[k] for k in ("rgb", "depth", "acc", "weights")],
            tape.gradient(loss, [rgb, sigma, t, deltas]))


_F64 = tf.TensorSpec([None], tf.float64)
# one ray of the float64 reference, traced once (eager, the per-ray loop was most of the
# fuzz's time)
_one_ray = tf.function(lambda rgb, sigma, t, deltas: _run(
    rgb, sigma, t, deltas, tf.zeros_like(sigma, tf.int32), 1, "tf"),
    input_signature=[tf.TensorSpec([None, 3], tf.float64), _F64, _F64, _F64],
    autograph=False)


def per_ray_float64(rgb, sigma, t, deltas, ids, rays):
    """composite_run's outputs and gradients by the TF path in float64, each ray alone:
    the definition (the TF path's global cumsum differences two large sums, and carries
    a NaN into every later ray; on one ray it does neither)."""
    outs = [np.zeros((rays, 3)), np.zeros(rays), np.zeros(rays), np.zeros(len(ids))]
    grads = [np.zeros(np.shape(x)) for x in (rgb, sigma, t, deltas)]
    for r in range(rays):
        sel = np.flatnonzero(ids == r)
        if not len(sel):
            continue
        o, g = _one_ray(*[tf.constant(np.asarray(x[sel], np.float64))
                          for x in (rgb, sigma, t, deltas)])
        o, g = [x.numpy() for x in o], [x.numpy() for x in g]
        outs[0][r], outs[1][r], outs[2][r] = o[0][0], o[1][0], o[2][0]
        outs[3][sel] = o[3]
        for full, part in zip(grads, g):
            full[sel] = part
    return outs, grads


@settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
          suppress_health_check=list(HealthCheck))
@given(packed_cases())
def fuzz_composite(case):
    rgb, sigma, t, deltas, ids, rays, breakage = case
    say("composite", len(ids), "samples", rays, "rays", breakage, "nonfinite sigma",
        int((~np.isfinite(sigma)).sum()))
    if breakage != "none" and (rays < 0 or (len(ids) and (ids.max() >= rays
                                                          or (np.diff(ids) < 0).any()))):
        try:
            native.composite(rgb, sigma, t, deltas, ids, rays)
        except tf.errors.InvalidArgumentError as e:
            assert "ray_ids" in str(e) or "num_rays" in str(e), e
            return
        raise AssertionError(f"composite accepted {breakage} ray ids")
    rays = max(rays, 0)
    got, d_got = composite_run(rgb, sigma, t, deltas, ids, rays, "native")
    want, d_want = per_ray_float64(rgb, sigma, t, deltas, ids, rays)
    for name, a, b in zip(("rgb", "depth", "acc", "weights"), got, want):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)
    for name, a, b in zip(("d_rgb", "d_sigma", "d_t", "d_deltas"), d_got, d_want):
        scale = np.max(np.abs(np.where(np.isfinite(b), b, 0)), initial=1.0)
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5 * scale, err_msg=name)


def broken_composite_inputs_are_refused() -> None:
    """Each input broken alone: an exception naming it, never a crash or a result."""
    ok = dict(rgb=tf.zeros([4, 3]), sigma=tf.ones([4]), t=tf.zeros([4]), deltas=tf.ones([4]),
              ray_ids=tf.constant([0, 0, 1, 2]), num_rays=3)
    for name, value in [("rgb", tf.zeros([4, 2])), ("sigma", tf.ones([3])),
                        ("t", tf.zeros([4, 1])), ("deltas", tf.ones([5])),
                        ("ray_ids", tf.constant([0, 1])), ("num_rays", tf.constant([3, 3])),
                        ("rgb", tf.zeros([4, 3], tf.float64))]:
        kw = {**ok, name: value}
        say("composite broken", name, getattr(value, "shape", value))
        try:
            native.composite(**kw)
        except REFUSED as e:
            if isinstance(e, tf.errors.InvalidArgumentError):
                assert name in str(e), f"the error does not name {name}: {e}"
            continue
        raise AssertionError(f"composite accepted a broken {name}")
