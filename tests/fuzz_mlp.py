"""The fused MLP op fuzzed (run by tests/native_fuzz.py mlp): networks of 1 to 4 layers,
widths 1 to 80, 0 to 200 points, inputs and weights with NaN, infinities, 1e30 and
zeros; and broken inputs (widths that do not chain, biases of the wrong length,
ranks, dtypes, isa). Each case is refused with an error naming the input, or equals the
definition (mlp_reference: the op's order of sums, in float32) forward and backward on
every instruction set the CPU runs: NaN and infinities where it has them, the finite
entries to rounding; bfloat16 products loosely."""

import numpy as np
import tensorflow as tf
from fuzz_common import EXAMPLES, REFUSED, say
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cheaper_nerf_tf import native


def accumulate(init, a, b, fused):
    """init [n, m] + a [n, k] b [k, m] in float32, one k after another in order, as the
    op's loops add them: each step rounded to float32, the product exact first (an FMA:
    fused) or rounded first (the portable path's multiply and add). So overflow meets the
    same infinities in the same order (inf + (-1e60) stays inf under an FMA)."""
    acc = np.broadcast_to(np.asarray(init, np.float32), (a.shape[0], b.shape[1])).copy()
    with np.errstate(all="ignore"):
        for k in range(a.shape[1]):
            prod = a[:, k, None].astype(np.float64) * b[None, k, :].astype(np.float64)
            if not fused:
                prod = prod.astype(np.float32).astype(np.float64)
            acc = (acc.astype(np.float64) + prod).astype(np.float32)
    return acc


def relu(z):
    """max(0, z) that keeps a NaN (the op's ReLU)."""
    return np.where(z > 0, z, np.where(np.isnan(z), z, np.float32(0)))


def mlp_reference(x, weights, biases, dy, fused=True):
    """y, dx, d_weights, d_biases of relu(...relu(x W0 + b0)...) W_L-1 + b_L-1 with the
    loss sum(y dy), summed in the op's order (accumulate; the weight gradients over the
    points in order, as one chunk of at most 512 points does), ReLU's gradient passing
    where the activation is > 0; in float32 as the op computes it."""
    x, dy = np.asarray(x, np.float32), np.asarray(dy, np.float32)
    hs = [x]
    for i, (w, b) in enumerate(zip(weights, biases)):
        z = accumulate(b, hs[-1], w, fused)
        if i + 1 < len(weights):
            hs.append(relu(z))
    dz = dy
    d_w, d_b = [None] * len(weights), [None] * len(weights)
    with np.errstate(all="ignore"):
        for i in reversed(range(len(weights))):
            d_w[i] = accumulate(np.float32(0), hs[i].T, dz, fused)
            d_b[i] = np.zeros(dz.shape[1], np.float32)
            for row in dz:
                d_b[i] = d_b[i] + row
            dh = accumulate(np.float32(0), dz, np.asarray(weights[i]).T, fused)
            dz = np.where(hs[i] > 0, dh, np.float32(0)) if i else dh
    return z, dz, d_w, d_b


def mlp_run(x, weights, biases, dy, **kw):
    """native.mlp's output and the gradients of sum(y dy) in x, weights and biases."""
    xs, ws, bs = tf.constant(x), [tf.constant(w) for w in weights], [tf.constant(b) for b in biases]
    with tf.GradientTape() as tape:
        tape.watch([xs, *ws, *bs])
        y = native.mlp(xs, ws, bs, **kw)
        loss = tf.reduce_sum(y * dy)
    g = tape.gradient(loss, [xs, *ws, *bs])
    n = len(ws)
    return y.numpy(), g[0].numpy(), [t.numpy() for t in g[1:1 + n]], [t.numpy() for t in g[1 + n:]]


def isas():
    """The instruction sets this CPU runs (auto resolves to one of them)."""
    found = []
    for isa in ("avx512", "avx2", "portable"):
        try:
            native.mlp(tf.zeros([1, 1]), [tf.zeros([1, 1])], [tf.zeros([1])], isa=isa)
            found.append(isa)
        except tf.errors.InvalidArgumentError:
            pass
    return found


def assert_same(got, want, name, rtol=1e-4):
    """NaN and the infinities where the definition has them; close to it elsewhere,
    relative to its largest finite entry."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=f"{name}: NaNs")
    inf = np.isinf(want)
    np.testing.assert_array_equal(got[inf], want[inf], err_msg=f"{name}: infinities")
    fin = np.isfinite(want)
    scale = np.max(np.abs(want[fin]), initial=1.0)
    np.testing.assert_allclose(got[fin], want[fin], rtol=rtol, atol=rtol * scale,
                               err_msg=name)


@st.composite
def networks(draw):
    layers = draw(st.integers(1, 4))
    dims = draw(st.lists(st.integers(1, 80), min_size=layers + 1, max_size=layers + 1))
    n = draw(st.sampled_from([0, 1, 2, 47, 48, 49, 97, 200]))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    special = draw(st.sampled_from([0.0, 0.0, 0.01, 0.2]))
    # no subnormals: TensorFlow's threads flush them to zero (0 * inf is NaN there)
    specials = [0.0, -0.0, 1.0, np.nan, np.inf, -np.inf, 1e30, -1e30, 0.5]

    def values(shape, scale):
        v = rng.normal(0, scale, shape)
        mask = rng.random(shape) < special
        v[mask] = rng.choice(specials, int(mask.sum()))
        return v.astype(np.float32)

    x = values((n, dims[0]), 1.0)
    weights = [values((a, b), 1 / np.sqrt(a)) for a, b in zip(dims[:-1], dims[1:])]
    biases = [values(b, 0.1) for b in dims[1:]]
    return x, weights, biases, values((n, dims[-1]), 1.0), draw(st.booleans())


@settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
          suppress_health_check=list(HealthCheck))
@given(networks())
def fuzz_mlp(case):
    x, weights, biases, dy, keep = case
    say("mlp", [w.shape for w in weights], len(x), "points", "keep" if keep else "recompute",
        "nonfinite", int(sum((~np.isfinite(a)).sum() for a in [x, *weights, *biases])))
    for isa in ISAS:
        want = mlp_reference(x, weights, biases, dy, fused=isa != "portable")
        got = mlp_run(x, weights, biases, dy, keep=keep, isa=isa)
        for name, g, w in zip(("y", "dx"), got[:2], want[:2]):
            assert_same(g, w, f"{isa} {name}")
        for i, (gw, gb, ww, wb) in enumerate(zip(got[2], got[3], want[2], want[3])):
            assert_same(gw, ww, f"{isa} d_weights[{i}]")
            assert_same(gb, wb, f"{isa} d_biases[{i}]")
    if native.mlp_bf16() and all(np.isfinite(a).all() for a in [x, *weights, *biases]):
        # products of bfloat16 operands: a ReLU whose input rounds across 0 moves its
        # unit's share of the gradient, so the whole is compared, loosely
        got = mlp_run(x, weights, biases, dy, bf16=True)
        for name, g, w in zip(("y", "dx"), got[:2], want[:2]):
            assert np.isfinite(g).all(), f"bf16 {name}: not finite for finite inputs"
            err = np.linalg.norm(g - w) / max(np.linalg.norm(w), 1e-3)
            assert err <= 0.25, f"bf16 {name}: {err:.3f} off the definition"


def broken_mlp_inputs_are_refused() -> None:
    """Each input broken alone: an exception naming it, never a crash or a result."""
    x, w, b = tf.zeros([5, 3]), [tf.zeros([3, 4]), tf.zeros([4, 2])], [tf.zeros([4]), tf.zeros([2])]
    cases = [
        ("weights[1]", dict(weights=[w[0], tf.zeros([3, 2])])),
        ("biases[0]", dict(biases=[tf.zeros([5]), b[1]])),
        ("biases", dict(biases=[b[0]])),
        ("x", dict(x=tf.zeros([5]))),
        ("width", dict(x=tf.zeros([5, 0]), weights=[tf.zeros([0, 4]), w[1]])),
        ("width", dict(weights=[w[0], tf.zeros([4, 2000])], biases=[b[0], tf.zeros([2000])])),
        ("float32", dict(x=tf.zeros([5, 3], tf.float64))),
        ("isa", dict(isa="sse9")),
        ("bf16", dict(bf16=True, isa="portable")),
    ]
    for name, broken in cases:
        kw = {**dict(x=x, weights=w, biases=b), **broken}
        say("mlp broken", name)
        try:
            native.mlp(kw.pop("x"), kw.pop("weights"), kw.pop("biases"), **kw)
        except REFUSED as e:
            assert name in str(e), f"the error does not name {name}: {e}"
            continue
        raise AssertionError(f"mlp accepted a broken {name}")
    grad = native._ops().fused_mlp_grad
    for name, dy, hidden in [("dy", tf.zeros([5, 3]), tf.zeros([0, 4])),
                             ("hidden", tf.zeros([5, 2]), tf.zeros([4, 4])),
                             ("hidden", tf.zeros([5, 2]), tf.zeros([5, 5]))]:
        say("mlp grad broken", name)
        try:
            grad(x, w, b, dy, hidden)
        except tf.errors.InvalidArgumentError as e:
            assert name in str(e), f"the error does not name {name}: {e}"
            continue
        raise AssertionError(f"mlp's gradient accepted a broken {name}")


ISAS = isas()
