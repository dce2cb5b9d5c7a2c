"""The C++ ops' edges (run by tests/native_fuzz.py edges, in its own process): every op,
forward and backward, given

  - counts near int32's limit (attributes, scalar inputs, and widths of tensors that
    hold no element): refused before anything is sized by them, or answered, never a
    crash or an allocation the machine cannot make;
  - int64 inputs past int32's range: refused by the wrapper naming the input, eagerly
    and inside a tf.function, never wrapped onto other values by a cast (in range they
    give the int32 input's result);
  - upstream gradients of another shape than the forward outputs: refused by every
    registered gradient, never a gradient that does not fit its variable.
"""

import numpy as np
import tensorflow as tf
from fuzz_common import REFUSED, refused, say

from cheaper_nerf_tf import native

NEAR_LIMIT = [2 ** 31 - 1, 2 ** 31 - 2, 2 ** 30 + 1]
PAST_INT32 = [2 ** 31, 2 ** 32 + 3, 2 ** 40, -(2 ** 31) - 1]


def answered_or_refused(label: str, call) -> None:
    """call() returns, or ends in a refusal: either is fine; a crash is not."""
    say(label)
    try:
        call()
    except REFUSED:
        pass


def composite_inputs(k=4, rays=3):
    return dict(rgb=tf.zeros([k, 3]), sigma=tf.ones([k]), t=tf.zeros([k]),
                deltas=tf.ones([k]), ray_ids=tf.constant([0, 0, 1, 2]), num_rays=rays)


def march_inputs(r=3, res=4):
    return dict(origins=tf.constant([[0.0, 0.0, -2.0]] * r),
                directions=tf.constant([[0.0, 0.0, 1.0]] * r), near=tf.zeros([r]),
                far=tf.fill([r], 4.0), dt=tf.fill([r], 0.05), count=tf.fill([r], 80),
                occupied=tf.ones([res ** 3], tf.bool), lower=tf.fill([3], -1.0),
                upper=tf.fill([3], 1.0), cell_size=tf.fill([3], 2.0 / res), resolution=res,
                seed=None, pool=1, budget=0)


def counts_near_the_limit() -> None:
    pts = tf.random.stateless_uniform([4, 3], [0, 1])
    grad_op = native._ops().composite_packed_grad
    for big in NEAR_LIMIT:
        refused("encode", "resolutions", lambda b=big: native.encode(
            pts, tf.zeros([125, 2]), [b], [0], [125]))
        refused("encode", "table", lambda b=big: native.encode(
            pts, tf.zeros([125, 2]), [4], [0], [b]))
        refused("encode_grad", "rows", lambda b=big: native.encode_grad(
            pts, tf.ones([4, 2]), [4], [0], [125], rows=b))
        refused("march", "resolution", lambda b=big: native.march(
            **{**march_inputs(), "resolution": b}))
        refused("march", "count", lambda b=big: native.march(
            **{**march_inputs(), "count": tf.fill([3], b)}))
        for name in ("pool", "budget"):  # in int32's range: an answer, or a refusal
            answered_or_refused(f"march {name} {big}", lambda n=name, b=big: native.march(
                **{**march_inputs(), n: b}))
        refused("composite", "num_rays", lambda b=big: native.composite(
            **{**composite_inputs(), "num_rays": b}))
        refused("composite's gradient", "num_rays", lambda b=big, kw=composite_inputs(): grad_op(
            kw["rgb"], kw["sigma"], kw["t"], kw["deltas"], kw["ray_ids"], b,
            tf.zeros([3, 3]), tf.zeros([3]), tf.zeros([3]), tf.zeros([4])))
        # widths of tensors that hold no element: allocatable at any size
        refused("mlp", "", lambda b=big: native.mlp(tf.zeros([0, b]), [tf.zeros([b, 0])],
                                                     [tf.zeros([0])]))
        refused("mlp's gradient", "", lambda b=big: native._ops().fused_mlp_grad(
            tf.zeros([0, b]), [tf.zeros([b, 0])], [tf.zeros([0])], tf.zeros([0, 0]),
            tf.zeros([0, 0])))
        answered_or_refused(f"field_head [0, {big}]", lambda b=big: native.field_head(
            tf.zeros([0, b]), tf.zeros([0, 3])))
        answered_or_refused(f"field_head's gradient [0, {big}]",
                            lambda b=big: native._ops().field_head_grad(
                                tf.zeros([0, b]), tf.zeros([0]), tf.zeros([0, 16])))


def int64_inputs_are_checked_before_the_cast() -> None:
    for value in PAST_INT32:
        big = tf.constant(value, tf.int64)
        refused("composite", "num_rays", lambda b=big: native.composite(
            **{**composite_inputs(), "num_rays": b}))
        ids = tf.constant([0, 0, 1, value], tf.int64)
        refused("composite", "ray_ids", lambda i=ids: native.composite(
            **{**composite_inputs(), "ray_ids": i}))
        in_graph = tf.function(lambda i: native.composite(
            **{**composite_inputs(), "ray_ids": i})[0], autograph=False)
        refused("composite in a tf.function", "ray_ids", lambda i=ids, g=in_graph: g(i))
        for name in ("pool", "budget"):
            refused("march", name, lambda n=name, b=big: native.march(
                **{**march_inputs(), n: b}))
        refused("march", "count", lambda b=big: native.march(
            **{**march_inputs(), "count": tf.fill([3], b)}))
    say("int64 in range equals int32")
    kw = composite_inputs()
    as_int32 = native.composite(**kw)
    as_int64 = native.composite(**{**kw, "ray_ids": tf.cast(kw["ray_ids"], tf.int64),
                                   "num_rays": tf.constant(3, tf.int64)})
    for a, b in zip(as_int32, as_int64):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    m = march_inputs()
    wide = {**m, "count": tf.cast(m["count"], tf.int64), "pool": tf.constant(2, tf.int64),
            "budget": tf.constant(5, tf.int64)}
    for a, b in zip(native.march(**{**m, "pool": 2, "budget": 5}), native.march(**wide)):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    refused("composite", "ray_ids", lambda: native.composite(
        **{**composite_inputs(), "ray_ids": tf.constant([0.0, 0.0, 1.0, 2.0])}))


def gradient(fn, inputs, upstream):
    """The gradients of fn's outputs at inputs, with the upstream gradients given (one per
    output; None: that output unused)."""
    with tf.GradientTape() as tape:
        tape.watch(inputs)
        outs = fn(*inputs)
        outs = list(outs) if isinstance(outs, (list, tuple)) else [outs]
    used = [o for o, u in zip(outs, upstream) if u is not None]
    return tape.gradient(used, inputs, output_gradients=[u for u in upstream if u is not None])


def upstream_gradients_must_fit_the_outputs() -> None:
    """Each registered gradient given one upstream gradient of another shape than its
    output (more rows, another width): refused, never a gradient that does not fit."""
    pts = tf.random.stateless_uniform([6, 3], [0, 2])
    table = tf.random.stateless_uniform([125, 2], [0, 3])
    encode = lambda p, t: native.encode(p, t, [4], [0], [125])  # noqa: E731
    for bad in (tf.ones([6, 4]), tf.ones([7, 2]), tf.ones([6, 3])):
        refused("encode's gradient", "", lambda b=bad: gradient(encode, [pts, table], [b]))
    kw = composite_inputs()
    floats = [kw["rgb"], kw["sigma"], kw["t"], kw["deltas"]]
    composite = lambda *f: native.composite(*f, kw["ray_ids"], 3)  # noqa: E731
    fine = [tf.zeros([3, 3]), tf.zeros([3]), tf.zeros([3]), tf.zeros([4])]
    for i, bad in enumerate([tf.zeros([3, 4]), tf.zeros([4]), tf.zeros([2]), tf.zeros([5])]):
        upstream = fine[:i] + [bad] + fine[i + 1:]
        refused("composite's gradient", "", lambda u=upstream: gradient(composite, floats, u))
    x, w, b = tf.ones([5, 8]), tf.ones([8, 4]), tf.zeros([4])
    mlp = lambda x, w, b: native.mlp(x, [w], [b])  # noqa: E731
    for bad in (tf.ones([5, 5]), tf.ones([6, 4])):
        refused("mlp's gradient", "dy", lambda u=bad: gradient(mlp, [x, w, b], [u]))
    out, dirs = tf.ones([5, 16]), tf.math.l2_normalize(tf.ones([5, 3]), -1)
    head = lambda o, v: native.field_head(o, v)  # noqa: E731
    for upstream in ([tf.ones([6]), tf.ones([5, 31])], [tf.ones([5]), tf.ones([5, 32])],
                     [None, tf.ones([5, 30])]):
        refused("field_head's gradient", "", lambda u=upstream: gradient(head, [out, dirs], u))


def edges_are_refused() -> None:
    counts_near_the_limit()
    int64_inputs_are_checked_before_the_cast()
    upstream_gradients_must_fit_the_outputs()
