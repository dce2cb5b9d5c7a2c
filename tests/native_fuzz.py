"""The C++ ops fuzzed, one op per process: `python tests/native_fuzz.py OP`.

tests/test_native_fuzz.py runs this in a subprocess, so that a crash (a signal, an abort)
fails that test instead of killing the test runner. Hypothesis draws shapes of size 0
and up, NaN, infinities and huge values, wrong dtypes, ranks and attributes; each case
must end in a Python exception (TensorFlow's InvalidArgumentError for what the op
refuses, TypeError or ValueError for what TensorFlow refuses before it) or in the result
of the reference: the TF path for valid layouts, a float64 numpy definition for the
arbitrary layouts the op accepts. Each case is printed before it runs, so that the last
line of a crashed run names it. Exit 0: every case held. $FUZZ_EXAMPLES: cases per
hypothesis search (default 100).

    OP: encode | encode_grad | march | composite | mlp | field_head | edges (every op's
    counts near int32's limit, int64 inputs and upstream gradients' shapes:
    tests/fuzz_edges.py) | threads (writes one fixed case's outputs of every op to the
    .npz given after it, with the intra-op thread count after that, for the one-thread
    against all-thread comparison)
"""

from __future__ import annotations

import sys

import numpy as np
import tensorflow as tf

if sys.argv[1:2] == ["threads"]:  # before anything creates TensorFlow's thread pools
    tf.config.threading.set_intra_op_parallelism_threads(int(sys.argv[3]))

from fuzz_common import EXAMPLES, REFUSED, SPECIAL, say  # noqa: E402
from fuzz_compositing import (  # noqa: E402
    broken_composite_inputs_are_refused,
    composite_run,
    fuzz_composite,
)
from fuzz_edges import edges_are_refused  # noqa: E402
from fuzz_field_head import broken_field_head_inputs_are_refused, fuzz_field_head  # noqa: E402
from fuzz_mlp import broken_mlp_inputs_are_refused, fuzz_mlp, mlp_run  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cheaper_nerf_tf import native  # noqa: E402
from cheaper_nerf_tf.fields.hash_encoding import CORNERS, PRIMES, HashEncoding  # noqa: E402
from cheaper_nerf_tf.rendering import marching, occupancy  # noqa: E402
from cheaper_nerf_tf.rendering.rays import clip_to_box  # noqa: E402


def values(draw, shape, lo=-0.2, hi=1.2, special=0.1, dtype=np.float32):
    """An array of shape with uniform values and, at a rate, the SPECIAL ones."""
    seed = draw(st.integers(0, 2 ** 31 - 1))
    rng = np.random.default_rng(seed)
    x = rng.uniform(lo, hi, shape)
    mask = rng.random(shape) < special
    x[mask] = rng.choice(SPECIAL, int(mask.sum()))
    return x.astype(dtype)


# --- the hash encoding ----------------------------------------------------------------------

def corners(points, n, offset, size):
    """The definition's 8 corners of float64 points [N, 3] at a level of resolution n
    (rows from offset, size of them): yields (table rows [N], trilinear weights [N]).
    Coordinates are clamped onto [0, 1], NaN read as 0."""
    x = points.astype(np.float64)
    x = np.where(x > 0, np.minimum(x, 1.0), 0.0)
    pos = x * n
    cell = np.minimum(np.floor(pos), n - 1)
    frac = pos - cell
    for c in CORNERS:
        v = cell.astype(np.uint64) + c.astype(np.uint64)
        if (n + 1) ** 3 > size:  # hashed
            h = ((v[:, 0] * np.uint64(PRIMES[0])) ^ (v[:, 1] * np.uint64(PRIMES[1]))
                 ^ (v[:, 2] * np.uint64(PRIMES[2])))
            i = (h & np.uint64(size - 1)).astype(np.int64)
        else:
            i = (v[:, 0] + v[:, 1] * (n + 1) + v[:, 2] * (n + 1) ** 2).astype(np.int64)
        yield offset + i, np.prod(np.where(c, frac, 1 - frac), -1)


def encode_ref(points, table, res, offsets, sizes) -> np.ndarray:
    """The encoding's definition (fields/hash_encoding.py) in float64 for any layout the
    op accepts: [N, 3] -> [N, L F]."""
    out = []
    for n, offset, size in zip(res, offsets, sizes):
        feat = np.zeros((len(points), table.shape[1]))
        for rows, w in corners(points, n, offset, size):
            feat += w[:, None] * table[rows].astype(np.float64)
        out.append(feat)
    return np.concatenate(out, -1) if out else np.zeros((len(points), 0))


def grad_ref(points, d_features, res, offsets, sizes, rows) -> np.ndarray:
    """The table's gradient [rows, F] of sum(encode_ref * d_features): the lookup is
    linear in the table, so each corner scatters its weight times d_features."""
    f = d_features.shape[1] // len(res)
    out = np.zeros((rows, f))
    for level, (n, offset, size) in enumerate(zip(res, offsets, sizes)):
        g = d_features[:, level * f:(level + 1) * f].astype(np.float64)
        for table_rows, w in corners(points, n, offset, size):
            np.add.at(out, table_rows, w[:, None] * g)
    return out


@st.composite
def layouts(draw):
    """Level attributes: mostly valid (in order, hashed sizes powers of 2), sometimes not."""
    levels = draw(st.integers(1, 4))
    res, offsets, sizes, end = [], [], [], 0
    for _ in range(levels):
        n = draw(st.integers(1, 40))
        size = draw(st.sampled_from([2 ** draw(st.integers(0, 9)), (n + 1) ** 3]))
        offsets.append(end + draw(st.sampled_from([0, 0, 0, 3])))
        res.append(n)
        sizes.append(size)
        end = offsets[-1] + size
    if draw(st.integers(0, 3)) == 0:  # a broken attribute
        which = draw(st.sampled_from(["res", "offsets", "sizes", "length"]))
        bad = draw(st.sampled_from([-1, 0, 7, 2 ** 21, -2 ** 40, 2 ** 50]))
        target = {"res": res, "offsets": offsets, "sizes": sizes}.get(which, res)
        if which == "length":
            target.append(4)
        else:
            target[draw(st.integers(0, levels - 1))] = bad
    return res, offsets, sizes


@st.composite
def encode_cases(draw):
    res, offsets, sizes = draw(layouts())
    used = max((o + s for o, s in zip(offsets, sizes)), default=0)
    f = draw(st.sampled_from([1, 2, 3, 4]))
    n = draw(st.sampled_from([0, 1, 7, 100, 1500]))
    rows = max(draw(st.sampled_from([used, used, used + 5, used - 1, 0])), 0)
    rows = min(rows, 1 << 20)
    points_shape = draw(st.sampled_from([(n, 3), (n, 3), (n, 3), (n, 2), (n,), (n, 3, 1)]))
    table_shape = draw(st.sampled_from([(rows, f), (rows, f), (rows,), (rows, 0)]))
    dtype = draw(st.sampled_from([np.float32] * 6 + [np.float64, np.int32]))
    pts = values(draw, points_shape, dtype=dtype if dtype != np.int32 else np.float32)
    if dtype == np.int32:
        pts = pts.astype(np.int32) if np.isfinite(pts).all() else pts
    table = values(draw, table_shape, -1.0, 1.0, special=0.0)
    return res, offsets, sizes, pts, table


@settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
          suppress_health_check=list(HealthCheck))
@given(encode_cases())
def fuzz_encode(case):
    res, offsets, sizes, pts, table = case
    say("encode", res, offsets, sizes, pts.shape, pts.dtype, table.shape)
    try:
        got = native.encode(tf.constant(pts), tf.constant(table), res, offsets, sizes).numpy()
    except REFUSED:
        return
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3, "accepted bad points"
    want = encode_ref(pts, table, res, offsets, sizes)
    assert got.shape == want.shape, (got.shape, want.shape)
    np.testing.assert_allclose(got, want, atol=1e-5)


@st.composite
def grad_cases(draw):
    res, offsets, sizes = draw(layouts())
    used = max((o + s for o, s in zip(offsets, sizes)), default=0)
    f = draw(st.sampled_from([1, 2, 4]))
    n = draw(st.sampled_from([0, 1, 9, 300, 2000]))
    rows = min(max(draw(st.sampled_from([used, used + 7, used - 1, 5, 0, -3])), -3), 1 << 20)
    width = draw(st.sampled_from([len(res) * f] * 4 + [len(res) * f + 1, 0]))
    g_shape = draw(st.sampled_from([(n, width)] * 4 + [(n + 1, width), (n,)]))
    pts = values(draw, (n, 3))
    g = values(draw, g_shape, -1.0, 1.0, special=0.0)
    return res, offsets, sizes, pts, g, rows


@settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
          suppress_health_check=list(HealthCheck))
@given(grad_cases())
def fuzz_encode_grad(case):
    res, offsets, sizes, pts, g, rows = case
    say("encode_grad", res, offsets, sizes, pts.shape, g.shape, rows)
    try:
        got = native.encode_grad(tf.constant(pts), tf.constant(g), res, offsets, sizes,
                                 rows).numpy()
    except REFUSED:
        return
    want = grad_ref(pts, g, res, offsets, sizes, rows)
    assert got.shape == want.shape, (got.shape, want.shape)
    np.testing.assert_allclose(got, want, atol=1e-4 * max(1.0, np.abs(want).max()))


def valid_encoding_matches_tf(seed: int) -> None:
    """A layout HashEncoding builds, with special values in the points: the C++ lookup
    equals the TF one exactly enough (the same float32 operations)."""
    enc = HashEncoding(4, 2, 9, 4, 64, kernel="native")
    enc.build()
    enc.table.assign(tf.random.stateless_uniform(enc.table.shape, [seed, 1], -1.0, 1.0))
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 1.5, (2000, 3)).astype(np.float32)
    mask = rng.random(x.shape) < 0.2
    x[mask] = rng.choice(SPECIAL, int(mask.sum()))
    x = tf.constant(x)
    say("encode layer", seed)
    xc = tf.where(x > 0.0, tf.minimum(x, 1.0), 0.0)
    np.testing.assert_allclose(enc(x).numpy(), enc.lookup_tf(xc).numpy(), atol=2e-6)


# --- the marcher ----------------------------------------------------------------------------

@st.composite
def march_scenes(draw):
    """A grid, a box and rays at it, some rays with NaN, inf or huge entries."""
    res = draw(st.sampled_from([1, 2, 5, 16]))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 31 - 1)))
    lo = rng.uniform(-2, 0, 3).astype(np.float32)
    hi = (lo + rng.uniform(0.5, 3, 3)).astype(np.float32)
    bits = rng.random(res ** 3) < draw(st.sampled_from([0.0, 0.1, 0.5, 1.0]))
    r = draw(st.sampled_from([0, 1, 13, 200]))
    o = rng.normal(0, 3, (r, 3)).astype(np.float32)
    d = rng.normal(0, 1, (r, 3)).astype(np.float32)
    special = draw(st.sampled_from([0.0, 0.05, 0.3]))
    for a in (o, d):
        mask = rng.random(a.shape) < special
        a[mask] = rng.choice([np.nan, np.inf, -np.inf, 1e30, 0.0], int(mask.sum()))
    d[: r // 7] = 0.0  # zero directions
    pool, budget = draw(st.sampled_from([(1, 0), (4, 0), (2, 50), (1, 7)]))
    jitter = draw(st.booleans())
    return res, lo, hi, bits, o, d, pool, budget, jitter


def march_both(res, lo, hi, bits, o, d, pool, budget, jitter):
    box = np.stack([lo, hi])
    grid = occupancy.OccupancyGrid(box, res)
    grid.set_occupied(bits)
    r = o.shape[0]
    o_t, d_t = tf.constant(o), tf.constant(d)
    near, far = clip_to_box(o_t, d_t, tf.fill([r], 0.1), tf.fill([r], 20.0), box)
    step = marching.auto_step(box, 64)
    per_ray = marching.max_per_ray(box, step)
    seed = tf.constant([5, 6], tf.int64) if jitter else None
    return [marching.march_pooled(o_t, d_t, near, far, grid, step, per_ray, pool, budget,
                                  seed=seed, kernel=kernel) for kernel in ("native", "tf")]


@settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=None,
          suppress_health_check=list(HealthCheck))
@given(march_scenes())
def fuzz_march(scene):
    res, lo, hi, bits, o, d, pool, budget, jitter = scene
    say("march", res, o.shape, pool, budget, jitter, "nonfinite rays",
        int((~np.isfinite(o).all(1) | ~np.isfinite(d).all(1)).sum()))
    (got, kept, factor), (want, kept_want, factor_want) = march_both(*scene)
    bad = ~(np.isfinite(o).all(1) & np.isfinite(d).all(1))
    assert not np.isin(got.ray_ids.numpy(), np.flatnonzero(bad)).any(), "a non-finite ray sampled"
    if jitter:  # another random stream: the structure only
        ids = got.ray_ids.numpy()
        assert (np.diff(ids) >= 0).all() and (ids < max(o.shape[0], 1)).all()
        t0, t1, tp = (x.numpy() for x in (got.t_starts, got.t_ends, got.t_points))
        assert (t0 <= tp).all() and (tp <= t1).all()
        return
    assert int(kept) == int(kept_want) and int(factor) == int(factor_want)
    for name in ("ray_ids", "t_starts", "t_ends", "order", "candidate"):
        np.testing.assert_array_equal(getattr(got, name).numpy(), getattr(want, name).numpy(),
                                      err_msg=name)
    for name in ("t_points", "points"):
        np.testing.assert_allclose(getattr(got, name).numpy(), getattr(want, name).numpy(),
                                   rtol=1e-5, atol=1e-5, err_msg=name)


def march_inputs(r=5, res=4):
    """The raw op's valid inputs, as a dict to break one at a time."""
    rng = np.random.default_rng(0)
    return dict(origins=tf.constant(rng.normal(size=(r, 3)), tf.float32),
                directions=tf.constant(rng.normal(size=(r, 3)), tf.float32),
                near=tf.zeros([r]), far=tf.fill([r], 3.0), dt=tf.fill([r], 0.1),
                count=tf.fill([r], 30), occupied=tf.ones([res ** 3], tf.bool),
                lower=tf.fill([3], -1.0), upper=tf.fill([3], 1.0),
                cell_size=tf.fill([3], 2.0 / res), resolution=res, seed=None, pool=1,
                budget=0)


BROKEN = {
    "directions": tf.zeros([5, 2]), "origins": tf.zeros([5]), "near": tf.zeros([4]),
    "far": tf.zeros([5, 1]), "dt": tf.zeros([6]), "count": tf.zeros([5], tf.int32)[:3],
    "occupied": tf.ones([63], tf.bool), "lower": tf.zeros([2]), "upper": tf.zeros([3, 1]),
    "cell_size": tf.zeros([3]), "pool": 0, "budget": -1, "resolution": 0,
    "seed": tf.zeros([3], tf.int64),
}


def broken_march_inputs_are_refused() -> None:
    """Each input broken alone: an exception naming it, never a crash or a result."""
    for name, value in list(BROKEN.items()) + [
            ("pool", tf.constant([1, 2])), ("count", tf.fill([5], 2 ** 30)),
            ("lower", tf.constant([0.0, np.nan, 0.0])), ("upper", tf.fill([3], -2.0)),
            ("cell_size", tf.constant([0.5, np.inf, 0.5])), ("resolution", 5000),
            ("origins", tf.zeros([5, 3], tf.float64)), ("count", tf.fill([5], 2.0))]:
        kw = march_inputs()
        kw[name] = value
        say("march broken", name, getattr(value, "shape", value))
        try:
            native.march(**kw)
        except REFUSED as e:
            if isinstance(e, tf.errors.InvalidArgumentError) and name not in (
                    "seed", "resolution", "count", "origins"):
                key = "occupied" if name == "occupied" else name
                assert key in str(e), f"the error does not name {name}: {e}"
            continue
        raise AssertionError(f"march accepted a broken {name}")


# --- one thread against all ---------------------------------------------------------------

def thread_case(path: str) -> None:
    """One fixed case of every op, its outputs saved to path."""
    enc = HashEncoding(6, 2, 10, 4, 64, kernel="native")
    enc.build()
    enc.table.assign(tf.random.stateless_uniform(enc.table.shape, [1, 2], -1.0, 1.0))
    x = tf.random.stateless_uniform([20000, 3], [3, 4], -0.1, 1.1)
    g = tf.random.stateless_normal([20000, enc.output_dim], [5, 6])
    rng = np.random.default_rng(7)
    scene = (16, np.full(3, -1.0, np.float32), np.full(3, 1.0, np.float32),
             rng.random(16 ** 3) < 0.3, rng.normal(0, 3, (3000, 3)).astype(np.float32),
             rng.normal(0, 1, (3000, 3)).astype(np.float32), 2, 0, True)
    got = march_both(*scene)[0][0]
    counts = rng.integers(0, 40, 3000)
    ids = np.repeat(np.arange(3000), counts).astype(np.int32)
    k = len(ids)
    comp, d_comp = composite_run(
        rng.random((k, 3)), 10.0 ** rng.uniform(-3, 3, k), rng.random(k),
        rng.uniform(0, 0.1, k), ids, 3000, "native")
    dims = [32, 64, 16]
    mlp = mlp_run(rng.normal(size=(5000, 32)).astype(np.float32),
                  [rng.normal(size=(a, b)).astype(np.float32) for a, b in zip(dims, dims[1:])],
                  [rng.normal(size=b).astype(np.float32) for b in dims[1:]],
                  rng.normal(size=(5000, 16)).astype(np.float32))
    mlp = [mlp[0], mlp[1], *mlp[2], *mlp[3]]
    np.savez(path, features=enc(x).numpy(), d_table=enc.lookup_grad(x, g).numpy(),
             **{f"mlp_{i}": a for i, a in enumerate(mlp)},
             **{f"composite_{i}": a for i, a in enumerate(comp + d_comp)},
             **{name: getattr(got, name).numpy() for name in
                ("ray_ids", "t_starts", "t_ends", "t_points", "points", "candidate")})


def main(argv) -> int:
    if not native.available():
        print(f"the C++ ops are unavailable: {native.why_not()}")
        return 3
    op = argv[1]
    if op == "threads":  # OP PATH THREADS (0: TensorFlow's default, every core)
        thread_case(argv[2])
    elif op == "encode":
        fuzz_encode()
        for seed in range(3):
            valid_encoding_matches_tf(seed)
    elif op == "encode_grad":
        fuzz_encode_grad()
    elif op == "march":
        broken_march_inputs_are_refused()
        fuzz_march()
    elif op == "composite":
        broken_composite_inputs_are_refused()
        fuzz_composite()
    elif op == "mlp":
        broken_mlp_inputs_are_refused()
        fuzz_mlp()
    elif op == "field_head":
        broken_field_head_inputs_are_refused()
        fuzz_field_head()
    elif op == "edges":  # every op: counts near int32's limit, int64 inputs, upstream shapes
        edges_are_refused()
    else:
        raise SystemExit(f"unknown op {op!r}")
    print("all cases held", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
