"""The hash field's head op fuzzed (run by tests/native_fuzz.py field_head): 0 to 200
points, 0 to 40 geometry features, outputs and directions with NaN, infinities, huge
values and signed zeros; and broken inputs (ranks, widths, point counts, dtypes). Each
case is refused with an error naming the input, or equals its definition bit for bit:
the split, fields/hash_encoding.py's spherical_harmonics and the concat run eagerly in
TF ops, forward and backward."""

import numpy as np
import tensorflow as tf
from fuzz_common import EXAMPLES, SPECIAL, refused, say
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cheaper_nerf_tf import native
from cheaper_nerf_tf.fields.hash_encoding import spherical_harmonics


def head_reference(out, viewdirs):
    """raw, color_in in TF's own ops, eagerly (each op rounds as the op does)."""
    raw, geo = tf.split(out, [1, out.shape[1] - 1], axis=1)
    return tf.reshape(raw, [-1]), tf.concat([geo, spherical_harmonics(viewdirs)], -1)


def head_run(fn, out, viewdirs, d_raw, d_color):
    """fn's outputs and the gradient of sum(raw d_raw) + sum(color_in d_color) in out."""
    out = tf.constant(out)
    with tf.GradientTape() as tape:
        tape.watch(out)
        raw, color = fn(out, tf.constant(viewdirs))
        loss = tf.reduce_sum(raw * d_raw) + tf.reduce_sum(color * d_color)
    return raw.numpy(), color.numpy(), tape.gradient(loss, out).numpy()


@st.composite
def heads(draw):
    n = draw(st.sampled_from([0, 1, 2, 17, 200]))
    geo = draw(st.sampled_from([0, 1, 15, 40]))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    special = draw(st.sampled_from([0.0, 0.05, 0.3]))

    def values(shape):
        v = rng.normal(0, 1, shape)
        mask = rng.random(shape) < special
        v[mask] = rng.choice(SPECIAL, int(mask.sum()))
        return v.astype(np.float32)

    return (values((n, 1 + geo)), values((n, 3)), rng.normal(size=n).astype(np.float32),
            rng.normal(size=(n, geo + 16)).astype(np.float32))


@settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
          suppress_health_check=list(HealthCheck))
@given(heads())
def fuzz_field_head(case):
    out, viewdirs, d_raw, d_color = case
    say("field_head", out.shape, "nonfinite", int((~np.isfinite(out)).sum()
                                                  + (~np.isfinite(viewdirs)).sum()))
    got = head_run(native.field_head, out, viewdirs, d_raw, d_color)
    want = head_run(head_reference, out, viewdirs, d_raw, d_color)
    for name, g, w in zip(("raw", "color_in", "d_out"), got, want):
        np.testing.assert_array_equal(g, w, err_msg=name)  # NaN where it has NaN


def broken_field_head_inputs_are_refused() -> None:
    """Each input broken alone: an exception naming it, never a crash or a result."""
    cases = [("out", tf.zeros([5]), tf.zeros([5, 3])),
             ("out", tf.zeros([5, 0]), tf.zeros([5, 3])),
             ("viewdirs", tf.zeros([5, 16]), tf.zeros([4, 3])),
             ("viewdirs", tf.zeros([5, 16]), tf.zeros([5, 2])),
             ("viewdirs", tf.zeros([5, 16]), tf.zeros([5, 3, 1])),
             ("float32", tf.zeros([5, 16], tf.float64), tf.zeros([5, 3]))]
    for name, out, viewdirs in cases:
        refused("field_head", name, lambda o=out, v=viewdirs: native.field_head(o, v))
    grad = native._ops().field_head_grad
    out = tf.zeros([5, 16])  # G = 15: d_raw [5], d_color_in [5, 31]
    for name, o, d_raw, d_color in [("d_raw", out, tf.zeros([5, 1]), tf.zeros([5, 31])),
                                    ("d_raw", out, tf.zeros([4]), tf.zeros([5, 31])),
                                    ("d_color_in", out, tf.zeros([5]), tf.zeros([4, 31])),
                                    ("d_color_in", out, tf.zeros([5]), tf.zeros([5, 15])),
                                    # a width the forward did not give: d_out would not
                                    # fit out
                                    ("d_color_in", out, tf.zeros([5]), tf.zeros([5, 32])),
                                    ("out", tf.zeros([5]), tf.zeros([5]), tf.zeros([5, 31])),
                                    ("out", tf.zeros([5, 0]), tf.zeros([5]),
                                     tf.zeros([5, 16]))]:
        refused("field_head's gradient", name,
                lambda o=o, r=d_raw, c=d_color: grad(o, r, c))
