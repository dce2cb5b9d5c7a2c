"""The proposal estimator (rendering/proposal.py, cheaper_prop): its resampling against a
numpy inverse CDF, the interlevel loss against its float64 definition, rays that miss
the box, empty and opaque rays, and the method trained, resumed and rendered on a
Blender-style and an NDC scene."""

import os

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.rendering import proposal
from conftest import FERN, shared_scene


def numpy_resample(edges, weights, n, padding, u):
    """The inverse CDF of (1 - p) w / sum w + p / B at quantiles u, one ray at a time."""
    out = []
    for e, w, q in zip(edges.astype(np.float64), weights.astype(np.float64), u):
        w = np.where(np.isfinite(w), np.maximum(w, 0), 0)
        b = len(w)
        pdf = w / w.sum() if w.sum() > 0 else np.full(b, 1 / b)
        pdf = (1 - padding) * pdf + padding / b
        cdf = np.concatenate([[0], np.cumsum(pdf)])
        cdf[-1] = 1.0
        out.append(np.interp(q, cdf, e))
    return np.array(out)


@pytest.mark.parametrize("padding", [0.0, 0.1, 1.0])
def test_resampling_is_the_inverse_cdf_of_the_padded_histogram(padding):
    rng = np.random.default_rng(0)
    r, b, n = 7, 12, 9
    edges = np.sort(rng.uniform(2, 6, (r, b + 1)), -1).astype(np.float32)
    weights = rng.exponential(1, (r, b)) * (rng.random((r, b)) < 0.6)
    weights[0] = 0.0  # an empty ray: evenly
    weights[1, 3] = np.inf  # not finite: read as 0
    weights = weights.astype(np.float32)
    got = proposal.resample_edges(edges, weights, n, padding=padding).numpy()
    u = (np.arange(n + 1) + 0.5) / (n + 1)
    np.testing.assert_allclose(got, numpy_resample(edges, weights, n, padding, [u] * r),
                               atol=2e-5)
    seed = tf.constant([3, 4], tf.int64)
    jittered = proposal.resample_edges(edges, weights, n, padding=padding, seed=seed).numpy()
    u = (np.arange(n + 1) + tf.random.stateless_uniform([r, n + 1], seed=seed).numpy()) / (n + 1)
    np.testing.assert_allclose(jittered, numpy_resample(edges, weights, n, padding, u),
                               atol=2e-5)
    for e in (got, jittered):
        assert (np.diff(e, axis=-1) >= 0).all()
        assert (e >= edges[:, :1] - 1e-6).all() and (e <= edges[:, -1:] + 1e-6).all()


def test_resampled_edges_follow_the_weight():
    """Most of the new intervals land in the one bin that holds most of the weight."""
    edges = np.linspace(0, 1, 33, dtype=np.float32)[None]
    w = np.full((1, 32), 1e-3, np.float32)
    w[0, 20] = 1.0
    e = proposal.resample_edges(edges, w, 32, padding=0.1).numpy()[0]
    mids = 0.5 * (e[1:] + e[:-1])
    inside = ((mids >= edges[0, 20]) & (mids <= edges[0, 21])).mean()
    assert inside > 0.8


def test_even_edges_span_the_ray_and_jitter_stays_sorted():
    near, far = tf.constant([2.0, 0.0, 1.0]), tf.constant([6.0, 1.0, 1.0])  # the last empty
    plain = proposal.even_edges(near, far, 8).numpy()
    np.testing.assert_allclose(plain[0], np.linspace(2, 6, 9), rtol=1e-6)
    jit = proposal.even_edges(near, far, 8, seed=tf.constant([1, 2], tf.int64)).numpy()
    assert (np.diff(jit, axis=-1) >= 0).all()
    np.testing.assert_array_equal(jit[:, [0, -1]], plain[:, [0, -1]])
    assert np.abs(jit - plain)[:, 1:-1].max() <= 0.5 * 4 / 8 + 1e-6
    assert (jit[2] == 1.0).all()


def brute_outer(t, t_env, w_env):
    """Float64: for each interval of t, the envelope weight of every envelope interval
    [t_env_j, t_env_j+1] with t_env_j+1 > t_i and t_env_j <= t_i+1."""
    out = np.zeros(t.shape[:-1] + (t.shape[-1] - 1,))
    for r in range(t.shape[0]):
        for i in range(t.shape[1] - 1):
            hit = (t_env[r, 1:] > t[r, i]) & (t_env[r, :-1] <= t[r, i + 1])
            out[r, i] = w_env[r][hit].sum()
    return out


def test_outer_weights_and_the_interlevel_loss_equal_their_float64_definitions():
    rng = np.random.default_rng(1)
    r, n, m = 5, 10, 14
    t = np.sort(rng.uniform(0, 1, (r, n + 1)), -1)
    t_env = np.sort(rng.uniform(-0.1, 1.1, (r, m + 1)), -1)
    t_env[0, 3] = t[0, 4]  # an envelope edge on an interval's edge
    t_env[0] = np.sort(t_env[0])
    t_env[1] = np.linspace(0.3, 0.4, m + 1)  # an envelope inside a few intervals
    w_env = rng.random((r, m)).astype(np.float64)
    w = rng.random((r, n)) * 0.2
    w[2] = 0.0
    want = brute_outer(t, t_env, w_env)
    got = proposal.outer_weights(tf.constant(t), tf.constant(t_env), tf.constant(w_env))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)
    eps = np.finfo(np.float32).eps
    loss = (np.maximum(w - want, 0) ** 2 / (w + eps)).sum(-1)
    f32 = lambda x: tf.constant(x, tf.float32)  # noqa: E731
    got = proposal.interlevel_loss(f32(t), f32(w), [(f32(t_env), f32(w_env))]).numpy()
    np.testing.assert_allclose(got, loss, rtol=2e-5, atol=1e-7)
    assert loss.min() == 0 and loss.max() > 0  # both sides of the hinge are met


def test_the_interlevel_loss_trains_the_proposal_alone():
    t = tf.constant(np.linspace(0, 1, 9)[None], tf.float32)
    w = tf.Variable(tf.constant([[0, 0, 0.9, 0.1, 0, 0, 0, 0]], tf.float32))
    w_env = tf.Variable(tf.fill([1, 4], 0.05))
    t_env = tf.constant(np.linspace(0, 1, 5)[None], tf.float32)
    with tf.GradientTape(persistent=True) as tape:
        loss = tf.reduce_sum(proposal.interlevel_loss(t, w, [(t_env, w_env)]))
    assert tape.gradient(loss, w) is None  # the field's weights are held constant
    g = tape.gradient(loss, w_env).numpy()[0]
    assert g[1] < 0 and g[0] == 0 and g[2] == 0 and g[3] == 0  # raise the bin under the peak


def test_annealing_runs_from_flat_to_the_histogram():
    assert float(proposal.anneal(0, 1000)) == 0.0
    assert float(proposal.anneal(1000, 1000)) == pytest.approx(1.0)
    assert float(proposal.anneal(5000, 1000)) == pytest.approx(1.0)
    assert float(proposal.anneal(100, 1000)) == pytest.approx(1 / 1.9)
    assert float(proposal.anneal(7, 0)) == 1.0


class Slab:
    """A density network of an analytic slab: sigma where |x| < 0.25, else 0."""

    def __init__(self, sigma):
        self.sigma = sigma
        self.trainable_variables = []

    def __call__(self, points):
        return tf.where(tf.abs(points[:, 0]) < 0.25, self.sigma, 0.0)


class SlabField:
    pool_factor = 1

    def __init__(self, sigma):
        self.slab = Slab(sigma)

    def __call__(self, points, viewdirs, **noise):
        sigma = tf.reshape(self.slab(tf.reshape(points, [-1, 3])), tf.shape(points)[:2])
        return tf.ones_like(points) * 0.25, sigma


@pytest.mark.parametrize("sigma", [0.0, 3.0, 1e10])
def test_rays_that_miss_the_box_empty_and_opaque_rays(sigma):
    """Rays along x through the slab, one that misses the box (near = far): rgb is the
    background where nothing is hit, the slab's colour where it is opaque, all finite,
    and the opaque field's samples fall in the slab."""
    from cheaper_nerf_tf.rendering import pipeline
    from cheaper_nerf_tf.rendering.samples import RayBatch

    sampler = proposal.ProposalSampler([Slab(sigma), Slab(sigma)], [16, 8], n_samples=8,
                                       padding=0.1, anneal_steps=0)
    o = tf.constant([[-2.0, 0, 0], [-2.0, 0.1, 0], [-2.0, 9.0, 0]])
    d = tf.constant([[1.0, 0, 0]] * 3)
    near, far = tf.constant([1.0, 1.0, 4.0]), tf.constant([3.0, 3.0, 4.0])
    bg = tf.constant([1.0, 1.0, 1.0])
    for seed in (None, tf.constant([0, 1], tf.int64)):
        batch = RayBatch(o, d, d, near, far)
        samples = sampler.sample(batch, pool=1, jitter=seed, training=seed is not None)
        out = pipeline.render_pass(SlabField(sigma), batch, samples, bg, use_mask=True)
        rgb, acc = out.rgb.numpy(), out.acc.numpy()
        assert np.isfinite(rgb).all() and np.isfinite(acc).all()
        np.testing.assert_allclose(rgb[2], 1.0)  # missed: the background
        assert acc[2] == 0
        if sigma == 0:
            np.testing.assert_allclose(rgb, 1.0)
        if sigma == 1e10:
            np.testing.assert_allclose(rgb[:2], 0.25, atol=1e-5)
            z = out.z_vals.numpy()[:2] - 2.0  # x of each sample
            assert (np.abs(z) < 0.25 + 2 / 16).mean() > 0.8
        if seed is not None:
            terms = sampler.loss_terms(samples, out)
            assert np.isfinite(terms["interlevel"].numpy()).all()


def prop_config(data_dir, run_dir, steps, **render):
    from cheaper_nerf_tf.config import (
        Config,
        DataConfig,
        HashConfig,
        ProposalConfig,
        RenderConfig,
        TrainConfig,
    )

    return Config(data=DataConfig(scene="embedded", data_dir=data_dir, procedural_size=16),
                  hash=HashConfig(hash_levels=4, hash_log2_size=10, hash_max_res=64,
                                  hash_hidden=16, hash_xla=False),
                  proposal=ProposalConfig(prop_samples=(16, 8), prop_levels=3,
                                          prop_log2_size=10, prop_max_res=32,
                                          prop_anneal_steps=10),
                  render=RenderConfig(method="cheaper_prop", n_samples=8, chunk=128,
                                      **render),
                  train=TrainConfig(run_dir=str(run_dir), batch_size=128, max_steps=steps,
                                    log_every=10, image_every=0, ckpt_every=0))


@pytest.mark.slow
@pytest.mark.heavy  # 120 steps and two renders: about 30 s on one core
def test_cheaper_prop_learns_resumes_and_renders(tiny_embedded, tmp_path):
    """On the embedded scene: the proposal networks are checkpointed and restored, the
    interlevel loss falls as they learn, PSNR rises, a restored run renders as the
    trainer does, and a resumed run goes on from its step."""
    from cheaper_nerf_tf.training.run import load_run
    from cheaper_nerf_tf.training.trainer import Trainer

    trainer = Trainer(prop_config(tiny_embedded, tmp_path / "run", 120), log=lambda s: None)
    assert trainer.grid is None and len(trainer.sampler.nets) == 2
    names = {v.path for v in trainer.trainable_variables}
    assert {"proposal_0/encoding/table", "proposal_1/density_out/bias"} <= names

    def interlevel(sampler):
        """The mean interlevel loss over a training view, the trained field's weights
        against sampler's proposals."""
        import dataclasses

        from cheaper_nerf_tf.rendering import rays as ray_lib

        pose = trainer.scene.poses[trainer.scene.splits["train"][0]]
        o, d = ray_lib.image_rays(trainer.scene.height, trainer.scene.width,
                                  trainer.scene.focal, pose)
        o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
        v = d / tf.norm(d, axis=-1, keepdims=True)
        ctx = dataclasses.replace(trainer.context, sampler=sampler)
        out = ctx.render(trainer.coarse, None, {"origins": o, "directions": d, "viewdirs": v},
                         trainer.cfg, seed=tf.constant([0, 5], tf.int64))
        return float(tf.reduce_mean(out.terms["interlevel"]))

    untrained = trainer.evaluate("test", write=False, with_lpips=False)["psnr"]
    first = trainer.train()
    assert first["steps_run"] == 120 and np.isfinite(first["loss"])
    fresh = trainer.method.build_sampler(trainer.cfg, trainer.scene, trainer.aabb, trainer.step)
    # the trained proposals bound the field's weights far better than untrained ones
    assert interlevel(trainer.sampler) < 0.3 * interlevel(fresh)
    trainer.save()
    run = load_run(prop_config(tiny_embedded, tmp_path / "run", 120), log=lambda s: None)
    for a, b in zip(run.sampler.trainable_variables, trainer.sampler.trainable_variables):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    pose = run.scene.poses[run.scene.splits["test"][0]]
    np.testing.assert_allclose(run.render_image(pose)["rgb"],
                               trainer.render_image(pose)["rgb"], atol=1e-6)
    learned = run.evaluate("test", write=False, with_lpips=False)["psnr"]
    # cheaper_hash reads 14.57 dB here after as many steps, cheaper_prop 14.34
    assert learned > untrained + 3, (untrained, learned)
    more = Trainer(prop_config(tiny_embedded, tmp_path / "run", 125), log=lambda s: None)
    assert more.train()["steps_run"] == 5


@pytest.mark.slow
def test_cheaper_prop_on_fern_in_ndc(tmp_path):
    """fern's NDC rays (near 0, far 1 in NDC, clipped to the NDC box): a few steps train
    finitely and a held-out view renders."""
    from cheaper_nerf_tf.cli.flags import config_from_flagfile
    from cheaper_nerf_tf.training.trainer import Trainer

    fern = shared_scene(FERN)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = config_from_flagfile(os.path.join(root, "experiments/configs/fern.flags"), [
        "--method=cheaper_prop", f"--data_dir={fern}", f"--run_dir={tmp_path / 'fern'}",
        "--max_steps=4", "--batch_size=64", "--n_samples=8", "--prop_samples=16",
        "--hash_log2_size=10", "--hash_levels=4", "--prop_log2_size=10", "--image_every=0",
        "--ckpt_every=0", "--log_every=1"])
    trainer = Trainer(cfg, log=lambda s: None)
    assert trainer.scene.ndc
    stats = trainer.train()
    assert stats["steps_run"] == 4 and np.isfinite(stats["loss"])
    view = trainer.render_image(trainer.scene.poses[trainer.scene.splits["test"][0]],
                                trainer.scene.downscaled(8))
    assert np.isfinite(view["rgb"]).all() and view["rgb"].std() > 0


def test_the_rounds_jitter_only_with_a_jitter_seed():
    """--noperturb trains on the evaluation's intervals (no jitter); a seed moves them."""
    sampler = proposal.ProposalSampler([Slab(3.0)], [16], n_samples=8, padding=0.1,
                                       anneal_steps=0)
    o, d = tf.constant([[-2.0, 0, 0]]), tf.constant([[1.0, 0, 0]])
    near, far = tf.constant([1.0]), tf.constant([3.0])
    plain = sampler.propose(o, d, near, far, 8).edges.numpy()
    trained = sampler.propose(o, d, near, far, 8, training=True).edges.numpy()
    np.testing.assert_array_equal(plain, trained)
    jittered = sampler.propose(o, d, near, far, 8, training=True,
                               seed=tf.constant([0, 1], tf.int64)).edges.numpy()
    assert not np.array_equal(plain, jittered)
