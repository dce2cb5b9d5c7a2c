"""Samples that follow the grid (cheaper_occ's marcher): packed rendering against naive
dense references, pooling across gaps, early stopping, rays that miss everything."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.data.procedural import AABB, AnalyticScene
from cheaper_nerf_tf.fields.base import PooledField
from cheaper_nerf_tf.rendering import compositing, marching, occupancy, pipeline, rays
from cheaper_nerf_tf.rendering.estimators import MarchingSampler
from cheaper_nerf_tf.rendering.samples import RayBatch


def render_marched(field, o, d, v, near, far, bg, grid, *, step, max_per_ray, use_mask,
                   early_stop=0.0, march_segments=1, points_per_ray=0):
    """One pass over the samples a MarchingSampler over grid gives rays [R]."""
    sampler = MarchingSampler(grid, step=step, max_per_ray=max_per_ray, early_stop=early_stop,
                              segments=march_segments, points_per_ray=points_per_ray)
    batch = RayBatch(o, d, v, near, far)
    return pipeline.render_pass(field, batch, sampler.sample(batch, pool=field.pool_factor),
                                bg, use_mask=use_mask)


def rays_through_box(n, seed=0):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = 4 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = -o / 4 + rng.normal(0, 0.15, (n, 3))
    d = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.5, 2.0, (n, 1))
    o, d = tf.constant(o, tf.float32), tf.constant(d, tf.float32)
    near, far = rays.clip_to_box(o, d, tf.fill([n], 0.0), tf.fill([n], 20.0), AABB)
    return o, d, tf.math.l2_normalize(d, -1), near, far


def exact_grid(scene, res=32):
    grid = occupancy.OccupancyGrid(AABB, res)
    grid.set_occupied(scene.box_occupancy(grid.cell_bounds().numpy()))
    return grid


def full_grid(res=8):
    return occupancy.OccupancyGrid(AABB, res)  # every cell occupied until refreshed


def dense_reference(field, o, d, v, near, far, step, k, background):
    """Naive: every candidate of every ray, padded to the longest ray, grouped k at a
    time in numpy (no grid), composited densely."""
    o, d, v, near, far = (x.numpy().astype(np.float64) for x in (o, d, v, near, far))
    rows = []
    for r in range(len(o)):
        dt = step / np.linalg.norm(d[r])
        n = int(np.ceil(max(far[r] - near[r], 0) / dt)) if far[r] > near[r] else 0
        t0 = near[r] + np.arange(n) * dt
        t1 = np.minimum(t0 + dt, far[r])
        tp = 0.5 * (t0 + t1)
        groups = [slice(i, min(i + k, n)) for i in range(0, n, k)]
        rows.append([(tp[g].mean(), (t1[g] - t0[g]).sum() * np.linalg.norm(d[r]))
                     for g in groups])
    width = max(1, max(len(x) for x in rows))
    t = np.zeros((len(o), width))
    delta = np.zeros((len(o), width))
    for r, row in enumerate(rows):
        for j, (tm, dl) in enumerate(row):
            t[r, j], delta[r, j] = tm, dl
    pts = o[:, None] + d[:, None] * t[..., None]
    rgb, sigma = field(tf.constant(pts, tf.float32), tf.constant(v, tf.float32))
    return compositing.render_dense(rgb, sigma, tf.constant(t, tf.float32),
                               tf.constant(delta, tf.float32), background)


@pytest.mark.parametrize("k", [1, 4])
def test_packed_rendering_equals_the_dense_reference(k):
    """With an all-occupied grid nothing is pruned: the packed path (march, pool,
    field on the kept points, render_packed) must equal padding every ray."""
    scene = AnalyticScene()
    field = PooledField(scene.field, k)
    o, d, v, near, far = rays_through_box(48)
    bg = tf.ones(3)
    step = 0.05
    out = render_marched(field, o, d, v, near, far, bg, full_grid(),
                         step=step,
                         max_per_ray=marching.max_per_ray(AABB, step),
                         use_mask=True)
    ref = dense_reference(scene.field, o, d, v, near, far, step, k, bg)
    for key in ("rgb", "acc", "depth"):
        np.testing.assert_allclose(getattr(out, key).numpy(), ref[key].numpy(), rtol=1e-4, atol=2e-5,
                                   err_msg=key)
    assert 0 < int(out.composited) < int(out.mlp_points)  # the mask dropped empty points


def test_an_exact_grid_prunes_without_changing_the_picture():
    scene = AnalyticScene()
    o, d, v, near, far = rays_through_box(64, seed=1)
    bg = tf.ones(3)
    step = 0.02
    common = dict(step=step, max_per_ray=marching.max_per_ray(AABB, step), use_mask=True)
    pruned = render_marched(PooledField(scene.field), o, d, v, near, far, bg,
                            exact_grid(scene), **common)
    dense = render_marched(PooledField(scene.field), o, d, v, near, far, bg,
                           full_grid(), **common)
    for key in ("rgb", "acc", "depth"):
        np.testing.assert_allclose(getattr(pruned, key).numpy(), getattr(dense, key).numpy(), rtol=1e-5,
                                   atol=1e-6, err_msg=key)
    assert int(pruned.mlp_points) < 0.5 * int(dense.mlp_points)
    exact = scene.render_exact(o, d, near, far)  # and the quadrature is close to the truth
    truth = exact["rgb"].numpy() + (1 - exact["acc"].numpy())[:, None]  # over white
    assert np.abs(pruned.rgb.numpy() - truth).mean() < 0.02


def test_pooling_starts_a_new_group_after_every_gap():
    cand = tf.constant([0, 1, 2, 5, 6, 7, 8, 9, 10, 0, 1, 2, 3], tf.int32)
    ray = tf.constant([0] * 9 + [1] * 4, tf.int32)
    t0 = tf.cast(cand, tf.float32) + tf.cast(ray, tf.float32) * 100
    samples = marching.Packed(ray_ids=ray, t_starts=t0, t_ends=t0 + 1, t_points=t0 + 0.5,
                            points=tf.stack([t0, t0, t0], -1), order=t0 / 20,
                            candidate=cand, num_rays=2)
    g = marching.pool(samples, 4)
    members = (g.t_ends - g.t_starts).numpy()  # unit intervals: the samples in each group
    np.testing.assert_array_equal(members, [3, 4, 2, 4])
    np.testing.assert_array_equal(g.ray_ids.numpy(), [0, 0, 0, 1])
    np.testing.assert_allclose(g.t_starts.numpy(), [0, 5, 9, 100])
    np.testing.assert_allclose(g.t_ends.numpy(), [3, 9, 11, 104])
    np.testing.assert_allclose(g.t_points.numpy(), [1.5, 7, 10, 102])
    np.testing.assert_allclose(g.points.numpy()[:, 0], [1.0, 6.5, 9.5, 101.5])


def test_early_stopping_skips_points_behind_opaque_matter():
    scene = AnalyticScene()
    o, d, v, near, far = rays_through_box(64, seed=2)
    bg = tf.ones(3)
    step = 0.02
    common = dict(step=step, max_per_ray=marching.max_per_ray(AABB, step), use_mask=True,
                  march_segments=4)
    full = render_marched(PooledField(scene.field), o, d, v, near, far, bg,
                          exact_grid(scene), **common)
    stopped = render_marched(PooledField(scene.field), o, d, v, near, far, bg,
                             exact_grid(scene),
                             early_stop=1e-4, **common)
    assert int(stopped.mlp_points) < int(full.mlp_points)
    np.testing.assert_allclose(stopped.rgb.numpy(), full.rgb.numpy(), atol=1e-3)


def test_rays_that_miss_the_box_or_cross_only_empty_cells_cost_nothing():
    scene = AnalyticScene()
    o = tf.constant([[5.0, 5.0, 5.0], [0.0, 0.0, 4.0]])
    d = tf.constant([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    near, far = rays.clip_to_box(o, d, tf.fill([2], 2.0), tf.fill([2], 6.0), AABB)
    empty = occupancy.OccupancyGrid(AABB, 8)
    empty.set_occupied(np.zeros(512, bool))
    bg = tf.constant([0.2, 0.4, 0.6])
    calls = []

    def field(points, viewdirs):
        calls.append(int(points.shape[0]))
        return scene.field(points, viewdirs)

    out = render_marched(PooledField(field), o, d, tf.math.l2_normalize(d, -1),
                         near, far, bg, empty, step=0.05,
                         max_per_ray=200,
                         use_mask=True)
    assert int(out.mlp_points) == 0 and int(out.samples) == 0
    np.testing.assert_allclose(out.rgb.numpy(), [[0.2, 0.4, 0.6]] * 2)
    np.testing.assert_allclose(out.acc.numpy(), [0, 0])
    assert all(np.isfinite(getattr(out, k).numpy()).all() for k in ("depth", "disp"))


@pytest.mark.slow
def test_marching_trains_resumes_exactly_and_compiles_once(tiny_embedded, tmp_path):
    from test_occupancy import occ_config

    from cheaper_nerf_tf.training.trainer import Trainer

    def config(run, **train):
        cfg = occ_config(tiny_embedded, run, **train)
        return cfg.replace(render={"render_step": -1, "points_per_ray": 8})

    straight = Trainer(config(tmp_path / "a"), log=lambda s: None)
    stats = straight.train()
    assert np.isfinite(stats["loss"]) and stats["mlp_points"] > 0
    assert straight._train_step.experimental_get_tracing_count() == 1
    first = Trainer(config(tmp_path / "b"), log=lambda s: None)
    first.train(until=2)  # stopped at step 2 of the same run
    second = Trainer(config(tmp_path / "b"), log=lambda s: None)
    second.train()
    for a, b in zip(straight.trainable_variables, second.trainable_variables):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(straight.grid.occupied.numpy(), second.grid.occupied.numpy())
    view = second.render_image(second.scene.poses[second.scene.splits["test"][0]])
    assert np.all(np.isfinite(view["rgb"])) and view["mlp_points"] > 0
