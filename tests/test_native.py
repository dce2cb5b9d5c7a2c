"""The C++ ops (cheaper_nerf_tf/native) against their pure-TF references and float64.

The hash encoding forward and backward, its registered gradient and the hash field on
either kernel; the marcher, exact without jitter; the fused Adam against Keras's; and
the fallback where the ops are missing (these run everywhere: the others skip one by
one where the ops are unavailable).
"""
import os
import subprocess
import sys

import keras
import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf import native
from cheaper_nerf_tf.fields.hash_encoding import CORNERS, PRIMES, HashEncoding
from cheaper_nerf_tf.fields.hash_field import HashField
from cheaper_nerf_tf.rendering import marching, occupancy
from cheaper_nerf_tf.rendering.rays import clip_to_box

needs_native = pytest.mark.skipif(not native.available(),
                                  reason=f"C++ ops unavailable: {native.why_not()}")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def encoding(levels=6, features=2, log2_size=10, min_res=4, max_res=64, kernel="native"):
    enc = HashEncoding(levels, features, log2_size, min_res, max_res, kernel=kernel)
    enc.build()
    enc.table.assign(tf.random.stateless_uniform(enc.table.shape, [1, 2], -1.0, 1.0))
    return enc


def points(n=3000, seed=0):
    """Points in and around the unit cube, with some exactly on its faces and corners."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.1, 1.1, (n, 3))
    x[:50] = rng.integers(0, 2, (50, 3))  # corners of the cube
    x[50:100, 0] = 1.0
    return tf.constant(x, tf.float32)


def encode_f64(enc, x):
    """The encoding in float64 numpy, from its definition (hash_encoding.py)."""
    x = np.clip(x.astype(np.float64), 0, 1)
    table = enc.table.numpy().astype(np.float64)
    out = []
    for level, n in enumerate(enc.resolutions):
        pos = x * n
        cell = np.minimum(np.floor(pos), n - 1)
        frac = pos - cell
        feat = 0
        for c in CORNERS:
            v = cell.astype(np.int64) + c
            if enc.hashed[level]:
                i = (v[:, 0] * PRIMES[0] ^ v[:, 1] * PRIMES[1] ^ v[:, 2] * PRIMES[2]) % enc.sizes[level]
            else:
                i = v[:, 0] + v[:, 1] * (n + 1) + v[:, 2] * (n + 1) ** 2
            w = np.prod(np.where(c, frac, 1 - frac), -1)
            feat = feat + w[:, None] * table[i + enc.offsets[level]]
        out.append(feat)
    return np.concatenate(out, -1)


@needs_native
@pytest.mark.parametrize("features,log2_size", [(2, 10), (1, 8), (4, 12), (3, 9)])
def test_encode_equals_the_tf_lookup_and_float64(features, log2_size):
    enc = encoding(features=features, log2_size=log2_size)
    assert any(enc.hashed) and not all(enc.hashed)  # hashed and dense levels both tested
    x = points()
    got = enc(x).numpy()
    assert got.shape == (3000, enc.output_dim)
    np.testing.assert_allclose(got, enc.lookup_tf(tf.clip_by_value(x, 0, 1)).numpy(),
                               atol=2e-6)
    np.testing.assert_allclose(got, encode_f64(enc, x.numpy()), atol=1e-5)


@needs_native
def test_encode_grad_equals_the_tf_gradient_and_the_registered_one():
    enc = encoding()
    x = tf.clip_by_value(points(), 0, 1)
    g = tf.random.stateless_normal([3000, enc.output_dim], [3, 4])
    with tf.GradientTape() as tape:
        total = tf.reduce_sum(enc.lookup_tf(x) * g)
    want = tf.convert_to_tensor(tape.gradient(total, enc.table)).numpy()
    got = enc.lookup_grad(x, g).numpy()
    np.testing.assert_allclose(got, want, atol=2e-4 * np.abs(want).max())
    with tf.GradientTape() as tape:  # through HashEncoding.call: the registered gradient
        total = tf.reduce_sum(enc(x) * g)
    registered = tape.gradient(total, enc.table)
    assert isinstance(registered, tf.Tensor)  # dense, not IndexedSlices
    np.testing.assert_array_equal(registered.numpy(), got)
    # float64: the gradient is the transpose of the (linear) lookup
    x64 = x.numpy()
    e = np.zeros(enc.table.shape)
    row = int(np.argmax(np.abs(want).sum(-1)))
    e[row, 0] = 1.0
    enc_unit = encoding()
    enc_unit.table.assign(e.astype(np.float32))
    np.testing.assert_allclose(got[row, 0], (encode_f64(enc_unit, x64) * g.numpy()).sum(),
                               rtol=1e-4)


@needs_native
def test_the_vector_loops_give_the_scalar_loops_bits():
    # F = 2 takes hash_kernels.h's block loops, F = 3 the scalar loop (ScalarCorners): a
    # third column of zeros leaves the other two summed in the same order, so the two
    # paths agree bit for bit, forward and backward, on hashed and dense levels, faces,
    # corners and points outside the cube
    enc = encoding(levels=8, features=2, log2_size=9, min_res=2, max_res=200)
    args = enc.resolutions, enc.offsets, enc.sizes
    assert any(enc.hashed) and not all(enc.hashed)
    x = points(5000, seed=3)
    t2 = enc.table
    t3 = tf.concat([t2, tf.zeros([t2.shape[0], 1])], 1)
    f2 = native.encode(x, t2, *args).numpy().reshape(5000, -1, 2)
    f3 = native.encode(x, t3, *args).numpy().reshape(5000, -1, 3)
    np.testing.assert_array_equal(f2, f3[..., :2])
    g2 = tf.random.stateless_normal([5000, f2.shape[1] * 2], [5, 6])
    g3 = tf.reshape(tf.concat([tf.reshape(g2, [5000, -1, 2]), tf.zeros([5000, f2.shape[1], 1])],
                              -1), [5000, -1])
    d2 = native.encode_grad(x, g2, *args, t2.shape[0]).numpy()
    d3 = native.encode_grad(x, g3, *args, t2.shape[0]).numpy()
    np.testing.assert_array_equal(d2, d3[:, :2])


@needs_native
@pytest.mark.parametrize("xla", [True, False])
def test_the_hash_field_is_the_same_on_either_kernel(xla):
    ref = HashField(num_levels=8, log2_table_size=12, max_res=128, kernel="tf", xla=xla)
    fast = HashField(num_levels=8, log2_table_size=12, max_res=128, kernel="native", xla=xla)
    for f in (ref, fast):
        f.build_for(64)
    ref.encoding.table.assign(tf.random.stateless_uniform(ref.encoding.table.shape, [5, 6],
                                                          -1.0, 1.0))
    for a, b in zip(ref.trainable_variables, fast.trainable_variables):
        b.assign(a)
    assert fast.encoding.kernel == "native" and not fast.uses_xla
    p = tf.random.stateless_uniform([4000, 3], [7, 8], -1.6, 1.6)
    d = tf.math.l2_normalize(tf.random.stateless_normal([4000, 3], [9, 10]), -1)
    outs = []
    for f in (ref, fast):
        with tf.GradientTape() as tape:
            rgb, sigma = f.query(p, d)
            loss = tf.reduce_sum(rgb * 0.3) + tf.reduce_sum(tf.math.log1p(sigma))
        outs.append((rgb.numpy(), sigma.numpy(),
                     [tf.convert_to_tensor(g).numpy()
                      for g in tape.gradient(loss, f.trainable_variables)]))
    np.testing.assert_allclose(outs[1][0], outs[0][0], atol=1e-5)
    np.testing.assert_allclose(outs[1][1], outs[0][1], rtol=1e-4, atol=1e-6)
    for got, want in zip(outs[1][2], outs[0][2]):
        np.testing.assert_allclose(got, want, atol=1e-4 * max(np.abs(want).max(), 1e-3))


def rays(n=700, seed=0):
    """Rays at a box from outside, some missing it, some of zero length."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3)) * 0.5 + [0.0, 0.0, 4.0]
    d = rng.normal(size=(n, 3)) * 0.3 + [0.0, 0.0, -1.0]
    d[:20] = [1.0, 0.0, 0.0]  # these miss the box
    return tf.constant(o, tf.float32), tf.constant(d, tf.float32)


@needs_native
def test_march_keeps_the_same_samples_as_the_tf_marcher():
    box = np.array([[-1.5, -1.0, -1.2], [1.5, 1.0, 1.2]], np.float32)
    grid = occupancy.OccupancyGrid(box, 32)
    rng = np.random.default_rng(1)
    bits = rng.random(32 ** 3) < 0.1
    bits[: 32 ** 3 // 2] |= rng.random(32 ** 3 // 2) < 0.4  # dense and sparse regions
    grid.set_occupied(bits)
    o, d = rays()
    r = int(o.shape[0])
    near, far = clip_to_box(o, d, tf.fill([r], 2.0), tf.fill([r], 6.0), box)
    far = tf.tensor_scatter_nd_update(far, [[30]], near[30:31])  # a zero-length ray
    step = marching.auto_step(box, 256)
    for max_per_ray in (marching.max_per_ray(box, step), 40):  # 40 truncates rays
        want = marching.march(o, d, near, far, grid, step, max_per_ray, kernel="tf")
        got = marching.march(o, d, near, far, grid, step, max_per_ray, kernel="native")
        assert int(got.size) == int(want.size) > 1000
        for name in ("ray_ids", "t_starts", "t_ends", "t_points", "points", "order",
                     "candidate"):
            np.testing.assert_array_equal(getattr(got, name).numpy(),
                                          getattr(want, name).numpy(), err_msg=name)
    # pooled as it marches: the groups of pool() by k, or by more where a budget of
    # points would be exceeded
    for k, budget in ((4, 0), (1, 2000), (2, tf.constant(500))):
        want, kept_want, factor_want = marching.march_pooled(
            o, d, near, far, grid, step, max_per_ray, k, budget, kernel="tf")
        got, kept, factor = marching.march_pooled(o, d, near, far, grid, step, max_per_ray,
                                                  k, budget, kernel="native")
        assert int(kept) == int(kept_want) and int(factor) == int(factor_want) >= k
        assert int(got.size) == int(want.size) < int(kept)
        for name in ("ray_ids", "t_starts", "t_ends", "order", "candidate"):
            np.testing.assert_array_equal(getattr(got, name).numpy(),
                                          getattr(want, name).numpy(), err_msg=name)
        for name in ("t_points", "points"):  # means: summed in another order
            np.testing.assert_allclose(getattr(got, name).numpy(), getattr(want, name).numpy(),
                                       rtol=1e-6, atol=1e-6, err_msg=name)
    # jittered: a point anywhere in its interval, repeatable for a seed, another draw
    # for another seed, and about as many kept samples as the TF marcher's jitter keeps
    full = marching.max_per_ray(box, step)
    seed = tf.constant([3, 4], tf.int64)
    a = marching.march(o, d, near, far, grid, step, full, seed=seed, kernel="native")
    b = marching.march(o, d, near, far, grid, step, full, seed=seed, kernel="native")
    c = marching.march(o, d, near, far, grid, step, full, seed=seed + 1, kernel="native")
    t = marching.march(o, d, near, far, grid, step, full, seed=seed, kernel="tf")
    np.testing.assert_array_equal(a.t_points.numpy(), b.t_points.numpy())
    assert not np.array_equal(a.t_points.numpy()[:100], c.t_points.numpy()[:100])
    u = ((a.t_points - a.t_starts) / (a.t_ends - a.t_starts)).numpy()
    assert u.min() >= 0 and u.max() < 1 and abs(u.mean() - 0.5) < 0.02
    assert abs(int(a.size) - int(t.size)) < 0.02 * int(t.size)


def test_fused_adam_equals_keras_adam():
    from cheaper_nerf_tf.methods.optimizers import FusedAdam

    def train(cls):
        variables = [keras.Variable(tf.random.stateless_normal([4096, 2], [0, 1])),
                     keras.Variable(tf.random.stateless_normal([32, 16], [0, 2]),
                                    name="kernel")]
        opt = cls(learning_rate=keras.optimizers.schedules.ExponentialDecay(1e-2, 100, 0.1),
                  beta_1=0.9, beta_2=0.99, epsilon=1e-15, weight_decay=1e-3)
        opt.exclude_from_weight_decay(var_list=variables[:1])
        opt.build(variables)
        step = tf.function(lambda grads: opt.apply(grads, variables))
        for k in range(8):
            step([tf.random.stateless_normal(v.shape, [k, 3]) for v in variables])
        return [v.numpy() for v in variables]

    for got, want in zip(train(FusedAdam), train(keras.optimizers.Adam)):
        np.testing.assert_allclose(got, want, atol=2e-6)


def test_without_the_ops_runs_use_tf_and_say_why():
    code = ("from cheaper_nerf_tf import native; "
            "from cheaper_nerf_tf.fields.hash_field import HashField; "
            "print(native.available(), native.resolve('auto'), HashField().encoding.kernel,"
            " native.why_not())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env={**os.environ, "CHEAPER_NERF_NATIVE": "0"})
    assert out.stdout.split()[:3] == ["False", "tf", "tf"], out.stderr[-2000:]
    assert "CHEAPER_NERF_NATIVE=0" in out.stdout


def test_asking_for_native_where_it_is_missing_is_a_one_line_error(monkeypatch, tmp_path):
    from cheaper_nerf_tf.config import Config
    from cheaper_nerf_tf.errors import ConfigError
    from cheaper_nerf_tf.training.run import Run

    monkeypatch.setattr(native, "available", lambda: False)
    monkeypatch.setattr(native, "why_not", lambda: "no C++ compiler (g++) on PATH")
    cfg = Config().replace(render={"method": "cheaper_hash", "kernels": "native"},
                           train={"run_dir": str(tmp_path)})
    with pytest.raises(ConfigError, match="--kernels=native: .*g\\+\\+.*use --kernels=auto"):
        Run(cfg)


FALLBACK_CODE = ("from cheaper_nerf_tf import native; "
                 "from cheaper_nerf_tf.fields.hash_field import HashField; "
                 "print(native.available(), native.resolve('auto'), HashField().encoding.kernel);"
                 " print(native.why_not())")


def test_a_failed_build_falls_back_to_tf_and_is_not_tried_again(tmp_path):
    # a compiler that logs each call and fails, as a broken toolchain would ($CXX honoured)
    cxx = tmp_path / "cxx"
    log = tmp_path / "calls"
    cxx.write_text(f"#!/bin/sh\necho called >> '{log}'\necho 'error: no toolchain' >&2\nexit 1\n")
    cxx.chmod(0o755)
    env = {**os.environ, "CXX": f"{cxx} -O2", "CHEAPER_NERF_NATIVE_DIR": str(tmp_path)}
    env.pop("CHEAPER_NERF_NATIVE", None)
    outs = [subprocess.run([sys.executable, "-c", FALLBACK_CODE], capture_output=True,
                           text=True, cwd=ROOT, env=env) for _ in range(2)]
    for out in outs:
        assert out.stdout.split()[:3] == ["False", "tf", "tf"], out.stderr[-2000:]
        assert "error: no toolchain" in out.stdout
    assert log.read_text().count("called") == 1  # the second process did not compile
    assert "remembered" in outs[1].stdout and "make install retries" in outs[1].stdout
    assert len(list(tmp_path.glob("_cpu_ops*.failed"))) == 1


def test_a_missing_compiler_falls_back_with_its_name(tmp_path):
    env = {**os.environ, "CXX": "false-cxx-that-is-not-there",
           "CHEAPER_NERF_NATIVE_DIR": str(tmp_path)}
    env.pop("CHEAPER_NERF_NATIVE", None)
    out = subprocess.run([sys.executable, "-c", FALLBACK_CODE], capture_output=True, text=True,
                         cwd=ROOT, env=env)
    assert out.stdout.split()[:3] == ["False", "tf", "tf"], out.stderr[-2000:]
    assert "no C++ compiler (false-cxx-that-is-not-there) on PATH" in out.stdout


def test_the_compiler_is_cxx_with_its_arguments(monkeypatch):
    monkeypatch.setenv("CXX", "ccache g++ -DX=1")
    assert native.compile_command("out.so")[:4] == ["ccache", "g++", "-DX=1", "-std=c++17"]
    monkeypatch.delenv("CXX")
    assert native.compile_command("out.so")[0] == "g++"
