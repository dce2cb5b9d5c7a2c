"""The hash encoding and the spherical harmonics against naive float64 references."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf import native
from cheaper_nerf_tf.fields.hash_encoding import (
    PRIMES,
    HashEncoding,
    level_resolutions,
    spherical_harmonics,
)


def naive_encoding(points, table, enc):
    """Instant-NGP's lookup, one point, level and corner at a time, in float64 and Python
    integers (no wraparound). Returns features [N, L F] and d(features . g)/d(table) for
    a given upstream g as a function."""
    table = np.asarray(table, np.float64)
    n_pts, feats = len(points), []
    rows_weights = []  # per point: [(row, weight, level)]
    for p in np.clip(np.asarray(points, np.float64), 0.0, 1.0):
        out, rw = [], []
        for level, n in enumerate(enc.resolutions):
            pos = p * n
            cell = np.minimum(np.floor(pos), n - 1)
            frac = pos - cell
            acc = np.zeros(table.shape[1])
            for c in range(8):
                d = ((c >> 2) & 1, (c >> 1) & 1, c & 1)
                v = [int(cell[k]) + d[k] for k in range(3)]
                if enc.hashed[level]:
                    i = (v[0] * PRIMES[0]) ^ (v[1] * PRIMES[1]) ^ (v[2] * PRIMES[2])
                    i %= enc.sizes[level]
                else:
                    i = v[0] + v[1] * (n + 1) + v[2] * (n + 1) ** 2
                w = np.prod([frac[k] if d[k] else 1.0 - frac[k] for k in range(3)])
                row = int(enc.offsets[level]) + i
                acc += w * table[row]
                rw.append((row, w, level))
            out.append(acc)
        feats.append(np.concatenate(out))
        rows_weights.append(rw)

    def grad(g):
        out = np.zeros_like(table)
        f = table.shape[1]
        for k in range(n_pts):
            for row, w, level in rows_weights[k]:
                out[row] += w * g[k, level * f:(level + 1) * f]
        return out

    return np.stack(feats), grad


def make(num_levels=4, log2=6, min_res=2, max_res=32, features=2, seed=0):
    enc = HashEncoding(num_levels, features, log2, min_res, max_res)
    enc.build((None, 3))
    rng = np.random.default_rng(seed)
    enc.table.assign(rng.normal(size=enc.table.shape).astype(np.float32))
    return enc


def check(enc, points, seed=1):
    x = tf.constant(points, tf.float32)
    g = np.random.default_rng(seed).normal(size=(len(points), enc.output_dim))
    with tf.GradientTape() as tape:
        out = enc(x)
        loss = tf.reduce_sum(out * tf.constant(g, tf.float32))
    grad = tf.convert_to_tensor(tape.gradient(loss, enc.table))
    want, want_grad = naive_encoding(points, enc.table.numpy(), enc)
    np.testing.assert_allclose(out.numpy(), want, atol=2e-5)
    np.testing.assert_allclose(grad.numpy(), want_grad(g), atol=2e-4)


def test_levels_are_geometric_and_dense_where_the_grid_fits():
    assert level_resolutions(16, 16, 1024)[0] == 16 and level_resolutions(16, 16, 1024)[-1] == 1024
    enc = make(num_levels=4, log2=6, min_res=2, max_res=32)
    assert enc.resolutions == [2, 5, 12, 32]
    assert enc.hashed == [False, True, True, True]  # 3^3 = 27 corners fit in 64 entries
    assert enc.sizes == [27, 64, 64, 64]


def test_features_and_table_gradients_match_the_naive_loop_at_random_points():
    rng = np.random.default_rng(3)
    check(make(), rng.uniform(0, 1, (50, 3)))


def test_points_on_cell_faces_corners_and_the_box_faces():
    enc = make()
    n = enc.resolutions[2]
    on_grid = np.array([[k / n, 0.5, 0.25] for k in range(n + 1)])  # cell faces at level 2
    corners = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 1], [0, 1, 0], [0.5, 0.5, 0.5]])
    outside = np.array([[-0.3, 0.5, 1.7], [2.0, -1.0, 0.5]])  # clamped onto the box
    check(enc, np.concatenate([on_grid, corners, outside]))


def test_colliding_hashes_accumulate_their_gradients():
    enc = make(num_levels=2, log2=3, min_res=8, max_res=64)  # 8 entries for 9^3 corners
    assert all(enc.hashed)
    check(enc, np.random.default_rng(5).uniform(0, 1, (40, 3)))


def test_the_table_starts_tiny_and_the_config_round_trips():
    enc = HashEncoding(3, 4, 10, 4, 64, name="h")
    enc.build((None, 3))
    assert np.abs(enc.table.numpy()).max() <= 1e-4
    again = HashEncoding.from_config(enc.get_config())
    assert (again.resolutions, again.sizes, again.output_dim) == (enc.resolutions, enc.sizes, 12)


@pytest.mark.parametrize("policy", ["float32", "mixed_bfloat16", "mixed_float16"])
def test_lookup_and_weights_stay_float32_under_every_policy(policy):
    """Only the finished features are cast: they equal the float32 features rounded once."""
    ref = make(seed=2)
    enc = HashEncoding(4, 2, 6, 2, 32, dtype=policy)
    enc.build((None, 3))
    enc.table.assign(ref.table)
    x = tf.constant(np.random.default_rng(4).uniform(0, 1, (64, 3)), tf.float32)
    out = enc(x)
    assert enc.table.dtype == tf.float32
    want = ref(x).numpy()
    np.testing.assert_array_equal(out.numpy(), tf.cast(want, out.dtype).numpy())


def test_spherical_harmonics_are_orthonormal_by_quadrature():
    """Gauss-Legendre in cos(theta) times uniform phi: exact for these polynomials."""
    nodes, weights = np.polynomial.legendre.leggauss(16)
    phi = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    ct, ph = np.meshgrid(nodes, phi, indexing="ij")
    st = np.sqrt(1 - ct ** 2)
    d = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3)
    w = (weights[:, None] * np.full(phi.shape, 2 * np.pi / len(phi))[None]).reshape(-1)
    y = spherical_harmonics(tf.constant(d, tf.float32)).numpy().astype(np.float64)
    gram = (y * w[:, None]).T @ y
    np.testing.assert_allclose(gram, np.eye(16), atol=1e-5)


# --- the hash field behind the field contract ------------------------------------------

def hash_field(**kw):
    from cheaper_nerf_tf.fields.hash_field import HashField

    kw = {"num_levels": 4, "log2_table_size": 8, "min_res": 4, "max_res": 32, "hidden": 16,
          **kw}
    return HashField(**kw).build_for(8)


def rays_of(n, seed=0, spread=1.6):
    rng = np.random.default_rng(seed)
    pts = tf.constant(rng.uniform(-spread, spread, (n, 3)), tf.float32)
    views = tf.math.l2_normalize(tf.constant(rng.normal(size=(n, 3)), tf.float32), -1)
    return pts, views


def test_the_xla_query_equals_the_plain_one_with_its_gradients():
    """Padding to a bucket, XLA and the custom gradient change nothing: outputs and every
    variable's gradient match the plain TensorFlow query (float32 round-off)."""
    fast, plain = hash_field(xla=True), hash_field(xla=False)
    for a, b in zip(fast.weights, plain.weights):
        b.assign(tf.random.stateless_normal(a.shape, [0, 1]) * 0.3)
        a.assign(b)
    pts, views = rays_of(1500)  # padded to the 1536 bucket
    grads = []
    for f in (fast, plain):
        with tf.GradientTape() as tape:
            rgb, sigma = f.query(pts, views)
            loss = tf.reduce_sum(rgb * rgb) + tf.reduce_sum(tf.sqrt(sigma + 1.0))
        grads.append([tf.convert_to_tensor(g).numpy()
                      for g in tape.gradient(loss, f.trainable_variables)])
        if f is fast:
            want_rgb, want_sigma = rgb.numpy(), sigma.numpy()
    rgb, sigma = plain.query(pts, views)
    np.testing.assert_allclose(want_rgb, rgb.numpy(), atol=1e-5)
    np.testing.assert_allclose(want_sigma, sigma.numpy(), rtol=1e-4, atol=1e-5)
    for a, b in zip(*grads):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4 * max(1.0, np.abs(b).max()))


def test_the_contract_pools_samples_and_zeroes_density_outside_the_box():
    f = hash_field(pool_factor=4)
    pts, views = rays_of(6 * 8, spread=5.0)
    pts = tf.reshape(pts, [6, 8, 3])
    rgb, sigma = f(pts, views[:6])
    assert rgb.shape == (6, 2, 3) and sigma.shape == (6, 2)
    pooled = tf.reduce_mean(tf.reshape(pts, [6, 2, 4, 3]), 2)
    q_rgb, q_sigma = f.query(tf.reshape(pooled, [-1, 3]), tf.repeat(views[:6], 2, axis=0))
    np.testing.assert_allclose(rgb.numpy().reshape(-1, 3), q_rgb.numpy(), atol=1e-6)
    np.testing.assert_allclose(sigma.numpy().reshape(-1), q_sigma.numpy(), rtol=1e-6)
    np.testing.assert_allclose(f.density(tf.reshape(pooled, [-1, 3])).numpy(), q_sigma.numpy(),
                               rtol=1e-6)
    outside = np.any(np.abs(pooled.numpy().reshape(-1, 3)) > 1.5, -1)
    assert outside.any() and (~outside).any()
    assert np.all(q_sigma.numpy()[outside] == 0) and np.all(q_sigma.numpy()[~outside] > 0)


def test_the_density_gradient_is_truncated_and_finite_for_huge_logits():
    from cheaper_nerf_tf.fields.hash_field import trunc_exp

    x = tf.constant([0.0, 10.0, 20.0, 1e4])
    with tf.GradientTape() as tape:
        tape.watch(x)
        y = trunc_exp(x)
        total = tf.reduce_sum(tf.minimum(y, 1e30))
    g = tape.gradient(total, x).numpy()
    assert g[1] == pytest.approx(np.exp(10.0), rel=1e-5)
    assert g[2] == pytest.approx(np.exp(15.0), rel=1e-5) and np.isfinite(g[3])


@pytest.mark.slow
# the TF path's run is over 20 s on one core of the slowest CPU kind met: heavy
@pytest.mark.parametrize("kernels", [
    pytest.param("tf", marks=pytest.mark.heavy),
    pytest.param("native", marks=pytest.mark.skipif(not native.available(),
                                                    reason="the C++ ops are unavailable"))])
def test_cheaper_hash_trains_resumes_and_renders(tiny_embedded, tmp_path, kernels):
    from cheaper_nerf_tf.config import Config, DataConfig, HashConfig, RenderConfig, TrainConfig
    from cheaper_nerf_tf.training.run import load_run
    from cheaper_nerf_tf.training.trainer import Trainer

    def cfg(steps):
        return Config(data=DataConfig(scene="embedded", data_dir=tiny_embedded,
                                      procedural_size=16),
                      hash=HashConfig(hash_levels=4, hash_log2_size=10, hash_max_res=64,
                                      hash_hidden=16),
                      render=RenderConfig(method="cheaper_hash", n_samples=16, chunk=128,
                                          occ_resolution=8, occ_warmup=3, occ_update_every=2,
                                          kernels=kernels),
                      train=TrainConfig(run_dir=str(tmp_path / "run"), batch_size=64,
                                        max_steps=steps, log_every=1, image_every=0,
                                        ckpt_every=0, precision="auto"))

    logs = []
    trainer = Trainer(cfg(6), log=logs.append)
    assert trainer.cfg.train.precision == "float32"
    first = trainer.train()
    assert first["steps_run"] == 6 and np.isfinite(first["loss"])
    assert int(trainer.grid.refreshes.numpy()) == 2  # after steps 3 and 5
    # the optimizer is Instant-NGP's, with weight decay on the MLP kernels only
    opt = trainer.optimizer
    assert opt.beta_2 == 0.99 and opt.epsilon == 1e-15
    decayed = {v.path for v in trainer.trainable_variables if opt._use_weight_decay(v)}
    assert decayed and all("kernel" in p for p in decayed)
    run = load_run(cfg(6), log=logs.append)
    assert run.step_value == 6 and not hasattr(run, "optimizer")
    view = run.render_image(run.scene.poses[run.scene.splits["test"][0]])
    again = trainer.render_image(run.scene.poses[run.scene.splits["test"][0]])
    np.testing.assert_allclose(view["rgb"], again["rgb"], atol=1e-6)
    more = Trainer(cfg(8), log=logs.append)
    assert more.train()["steps_run"] == 2
    # XLA compiled a bounded set of sizes, each logged once per trainer (the C++ lookup
    # runs beside TF's own ops, with no XLA program)
    compiled = [line for line in logs if "XLA field compiled" in line]
    assert bool(trainer.xla_shapes) == (kernels == "tf")
    assert len(compiled) == len(trainer.xla_shapes) + len(more.xla_shapes)


def test_the_finest_level_follows_the_pixels_the_box_spans():
    from types import SimpleNamespace

    from cheaper_nerf_tf.methods.cheaper_hash import pixels_across, scene_hash_max_res

    box = np.array([[-1.5] * 3, [1.5] * 3])
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[4, 0, 0], [0, 4, 0], [0, 0, 4], [-4, 0, 0]]

    def blender(size):  # lego's cameras: 4 units out, focal 138.9 px per 100 px of image
        return SimpleNamespace(ndc=False, poses=poses, splits={"train": np.arange(4)},
                               focal=1.389 * size, height=size, width=size)

    assert pixels_across(blender(100), box) == pytest.approx(3 * 138.9 / 4)
    # thumbnails keep the tuned 512; an 800x800 release scene spans 833 px: 2048
    assert [scene_hash_max_res(blender(s), box) for s in (100, 200, 800)] == [512, 512, 2048]
    fern = SimpleNamespace(ndc=True, height=378, width=504)  # NDC: the image spans [-1, 1]
    ndc_box = np.array([[-1.5, -1.5, -1.0], [1.5, 1.5, 1.0]])
    assert pixels_across(fern, ndc_box) == pytest.approx(756)
    assert scene_hash_max_res(fern, ndc_box) == 2048


# --- the levels' coarse-to-fine release (--hash_release_steps) ----------------------------

def test_levels_are_released_coarse_to_fine_over_the_steps():
    from cheaper_nerf_tf.fields.hash_field import level_weights

    # 16 levels: 4 from the start, one more every 12 of 144 steps, fading in
    np.testing.assert_array_equal(level_weights(0, 144, 16, 1), [1] * 4 + [0] * 12)
    np.testing.assert_allclose(level_weights(6, 144, 16, 1), [1] * 4 + [0.5] + [0] * 11)
    np.testing.assert_array_equal(level_weights(144, 144, 16, 2), np.ones(32))
    np.testing.assert_array_equal(level_weights(10 ** 6, 144, 16, 2), np.ones(32))
    np.testing.assert_array_equal(level_weights(0, 0, 3, 2), np.ones(6))  # off
    # each level's F features share its weight, level-major as the encoding's output
    np.testing.assert_array_equal(level_weights(0, 10, 4, 2), [1, 1, 0, 0, 0, 0, 0, 0])


def test_a_withheld_level_neither_shows_nor_learns_until_released():
    """At step 0 the fine levels' table rows get no gradient and changing them changes
    nothing; once released (release(steps)) the field is the unreleased one's."""
    held, free = hash_field(release_steps=8, xla=False), hash_field(xla=False)
    for a, b in zip(free.trainable_variables, held.trainable_variables):
        b.assign(tf.random.stateless_normal(a.shape, [0, 2]) * 0.3)
        a.assign(b)
    assert [v.path for v in held.weights if not v.trainable] == ["level_weights"]
    enc = held.encoding
    fine_rows = slice(int(enc.offsets[1]), None)  # 4 levels: level 0 alone starts
    pts, views = rays_of(400, spread=1.4)
    with tf.GradientTape() as tape:
        rgb, sigma = held.query(pts, views)
        loss = tf.reduce_sum(rgb) + tf.reduce_sum(sigma)
    g = tf.convert_to_tensor(tape.gradient(loss, enc.table)).numpy()
    assert np.abs(g[:int(enc.offsets[1])]).max() > 0 and np.all(g[fine_rows] == 0)
    table = enc.table.numpy()
    enc.table.assign(np.concatenate([table[:int(enc.offsets[1])],
                                     table[fine_rows] + 1.0]))
    np.testing.assert_allclose(held.query(pts, views)[0].numpy(), rgb.numpy(), atol=1e-6)
    enc.table.assign(table)
    held.release(8)
    for a, b in zip(held.query(pts, views), free.query(pts, views)):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-6, atol=1e-6)


@pytest.mark.slow
@pytest.mark.skipif(not native.available(), reason="the C++ ops are unavailable")
def test_a_run_releases_its_levels_by_its_step_and_keeps_them_in_its_checkpoint(
        tiny_embedded, tmp_path):
    from cheaper_nerf_tf.config import Config, DataConfig, HashConfig, RenderConfig, TrainConfig
    from cheaper_nerf_tf.fields.hash_field import level_weights
    from cheaper_nerf_tf.training.run import load_run
    from cheaper_nerf_tf.training.trainer import Trainer

    def cfg(steps):
        return Config(data=DataConfig(scene="embedded", data_dir=tiny_embedded,
                                      procedural_size=16),
                      hash=HashConfig(hash_levels=4, hash_log2_size=10, hash_max_res=64,
                                      hash_hidden=16, hash_release_steps=4),
                      render=RenderConfig(method="cheaper_prop", n_samples=8, chunk=128),
                      train=TrainConfig(run_dir=str(tmp_path / "run"), batch_size=32,
                                        max_steps=steps, log_every=1, image_every=0,
                                        ckpt_every=1))

    trainer = Trainer(cfg(2), log=lambda s: None)
    trainer.train()
    want = level_weights(2, 4, 4, 2)
    assert 0 < want.sum() < 8
    np.testing.assert_array_equal(trainer.coarse.level_weights.numpy(), want)
    np.testing.assert_array_equal(load_run(cfg(2), log=lambda s: None).coarse
                                  .level_weights.numpy(), want)
    Trainer(cfg(6), log=lambda s: None).train()
    np.testing.assert_array_equal(load_run(cfg(6), log=lambda s: None).coarse
                                  .level_weights.numpy(), np.ones(8))
