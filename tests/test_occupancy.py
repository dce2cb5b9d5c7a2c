"""The occupancy grid (cheaper_occ): exact where it should be, empty-safe, checkpointed."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.cli.flags import config_from_flagfile
from cheaper_nerf_tf.config import Config, DataConfig, ModelConfig, RenderConfig, TrainConfig
from cheaper_nerf_tf.data import procedural
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.fields.base import PooledField
from cheaper_nerf_tf.fields.nerf import NeRFField
from cheaper_nerf_tf.methods import render_config
from cheaper_nerf_tf.rendering import estimators, occupancy, pipeline, rays
from cheaper_nerf_tf.rendering.estimators import OccupancyEstimator, grid_sampler
from cheaper_nerf_tf.rendering.samples import Intervals, Noise, RayBatch
from cheaper_nerf_tf.training.trainer import Trainer
from conftest import FERN, shared_scene

SCENE = procedural.AnalyticScene()


def exact_grid(resolution=32):
    grid = occupancy.OccupancyGrid(procedural.AABB, resolution, threshold=0.0)
    grid.set_occupied(SCENE.box_occupancy(grid.cell_bounds().numpy()))
    return grid


def view_rays(size=24, pose_seed=3):
    focal = 0.5 * size / np.tan(0.5 * procedural.CAMERA_ANGLE_X)
    c2w = procedural.camera_poses(1, seed=pose_seed, random=False)[0]
    o, d = rays.image_rays(size, size, focal, c2w)
    o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
    return {"origins": o, "directions": d, "viewdirs": tf.math.l2_normalize(d, -1)}


def test_cell_index_and_cell_points_are_inverse():
    grid = occupancy.OccupancyGrid([[-1, -2, 0], [1, 2, 3]], 8)
    cells = tf.range(grid.num_cells)
    jitter = tf.random.stateless_uniform([grid.num_cells, 3], [0, 1], 0.01, 0.99)
    idx, inside = grid.cell_index(grid.cell_points(cells, jitter))
    np.testing.assert_array_equal(idx.numpy(), cells.numpy())
    assert inside.numpy().all()
    corners = tf.constant([[-1, -2, 0], [1, 2, 3], [1.01, 0, 1], [0, 0, -0.01]], tf.float32)
    idx, inside = grid.cell_index(corners)
    np.testing.assert_array_equal(inside.numpy(), [True, True, False, False])
    assert idx.numpy()[1] == grid.num_cells - 1  # the upper corner belongs to the last cell


def test_grid_refreshed_from_the_analytic_density_keeps_every_occupied_cell():
    """The refresh code of training, run on the true density, misses no cell that holds
    matter (exact box-primitive overlap), while pruning most of the box."""
    grid = occupancy.OccupancyGrid(procedural.AABB, 32, threshold=0.0, step_size=0.25)
    stats = grid.refresh(SCENE.density, tf.constant([0, 7]), samples_per_cell=8, dilation=1)
    truth = SCENE.box_occupancy(grid.cell_bounds().numpy())
    bits = grid.occupied.numpy()
    assert truth.any() and not (truth & ~bits).any(), "a cell with matter was pruned"
    assert bits.mean() < 0.25 and truth.mean() < bits.mean()
    assert int(stats["queried_points"]) == 8 * grid.num_cells
    assert int(grid.refreshes.numpy()) == 1


def test_partial_refresh_decays_and_visits_random_and_occupied_cells():
    grid = occupancy.OccupancyGrid([[0, 0, 0], [1, 1, 1]], 4, threshold=0.5, decay=0.5)
    grid.refresh(lambda p: tf.ones(tf.shape(p)[:1]), tf.constant([0, 1]))
    assert grid.occupied.numpy().all()
    np.testing.assert_allclose(grid.estimate.numpy(), 1.0)
    stats = grid.refresh(lambda p: tf.zeros(tf.shape(p)[:1]), tf.constant([0, 2]),
                         fraction=0.25)
    est = grid.estimate.numpy()
    assert int(stats["queried_points"]) == 2 * 16  # 16 random cells and 16 occupied ones
    assert set(np.unique(est)) <= {0.5, 1.0} and (est == 0.5).any()
    # visited cells decayed to 0.5, at the threshold (min(mean, 0.5) = 0.5): empty
    np.testing.assert_array_equal(grid.occupied.numpy(), est > 0.5)


@pytest.mark.parametrize("pool", [1, 4])
def test_pruned_rendering_equals_dense_rendering_where_the_grid_is_exact(pool):
    batch = view_rays()
    field = PooledField(SCENE.field, pool)
    common = dict(n_samples=128, pool_factor=pool, perturb=False, ray_clip="none")
    dense_cfg = render_config(method="cheaper", **common)  # the mask is exact: dense
    occ_cfg = render_config(method="cheaper_occ", early_stop=0.0, render_step=0, **common)
    bg = tf.constant([1.0, 1.0, 1.0])
    dense = pipeline.render_rays(field, None, batch, 2.0, 6.0, bg, dense_cfg).coarse
    pruned = pipeline.render_rays(field, None, batch, 2.0, 6.0, bg, occ_cfg,
                                  sampler=grid_sampler(exact_grid(), occ_cfg, None)).coarse
    for key in ("rgb", "depth", "acc"):
        np.testing.assert_allclose(getattr(pruned, key).numpy(), getattr(dense, key).numpy(), atol=1e-5,
                                   err_msg=key)
    assert int(pruned.mlp_points) < 0.5 * int(dense.mlp_points)
    assert int(pruned.composited) == int(dense.composited)

    # clipping to the box and stopping opaque rays early change the result by < 1e-3
    stop_cfg = render_config(method="cheaper_occ", early_stop=1e-4, march_segments=4, render_step=0,
                            **{**common, "ray_clip": "aabb"})
    clipped_dense_cfg = render_config(method=dense_cfg.method, **{**common, "ray_clip": "aabb"})
    ref = pipeline.render_rays(field, None, batch, 2.0, 6.0, bg, clipped_dense_cfg,
                               aabb=procedural.AABB).coarse
    fast = pipeline.render_rays(field, None, batch, 2.0, 6.0, bg, stop_cfg,
                                sampler=grid_sampler(exact_grid(), stop_cfg, None),
                                aabb=procedural.AABB).coarse
    np.testing.assert_allclose(fast.rgb.numpy(), ref.rgb.numpy(), atol=1e-3)
    assert int(fast.mlp_points) < int(pruned.mlp_points)


def test_an_all_empty_grid_renders_the_background_with_a_network():
    field = NeRFField(depth=2, width=16, skips=(), multires=2, multires_views=1,
                      pool_factor=4).build_for(16)
    grid = occupancy.OccupancyGrid(procedural.AABB, 8)
    grid.set_occupied(np.zeros(grid.num_cells, bool))
    cfg = render_config(method="cheaper_occ", n_samples=16, n_importance=8, render_step=0)
    batch = view_rays(size=8)
    bg = tf.constant([0.2, 0.4, 0.6])
    with tf.GradientTape() as tape:
        out = pipeline.render_rays(field, field, batch, 2.0, 6.0, bg, cfg,
                                   seed=tf.constant([1, 2]),
                                   sampler=grid_sampler(grid, cfg, procedural.AABB),
                                   aabb=procedural.AABB)
        loss = tf.reduce_mean(out.fine.rgb)
    grads = tape.gradient(loss, field.trainable_variables)
    for stage in ("coarse", "fine"):
        o = getattr(out, stage)
        np.testing.assert_allclose(o.rgb.numpy(), np.tile(bg.numpy(), (64, 1)), atol=1e-6)
        assert float(tf.reduce_max(o.acc)) == 0.0 and int(o.mlp_points) == 0
        assert np.isfinite(o.depth.numpy()).all() and np.isfinite(o.disp.numpy()).all()
    assert all(g is None or np.isfinite(g.numpy()).all() for g in grads)


def test_rays_that_miss_the_box_cost_no_field_evaluation():
    calls = []

    def field(points, viewdirs):
        calls.append(int(points.shape[0]))
        return SCENE.field(points, viewdirs)

    grid = occupancy.OccupancyGrid(procedural.AABB, 8)  # all cells occupied
    o = tf.constant([[0.0, 3.0, 4.0], [5.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    d = tf.math.l2_normalize(tf.constant([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0],
                                          [0.0, 0.0, -1.0]]), -1)
    batch = {"origins": o, "directions": d, "viewdirs": d}
    cfg = render_config(method="cheaper_occ", n_samples=32, perturb=False, early_stop=0.0,
                       render_step=0)
    out = pipeline.render_rays(PooledField(field), None, batch, 2.0, 6.0, tf.ones(3), cfg,
                               sampler=grid_sampler(grid, cfg, procedural.AABB),
                               aabb=procedural.AABB).coarse
    # only the third ray (down the z axis, through the box) reaches the field, with all
    # but its last sample, which sits on the clipped far bound (an interval of length 0)
    assert int(out.mlp_points) == 31 and sum(calls) == 31
    np.testing.assert_allclose(out.rgb.numpy()[:2], 1.0)
    assert float(out.acc[2]) > 0.9


def test_flat_query_and_density_match_the_pooled_field_call():
    field = NeRFField(depth=3, width=32, skips=(1,), multires=3, multires_views=2,
                      pool_factor=4).build_for(8)
    pts = tf.random.stateless_normal([5, 8, 3], [0, 3])
    views = tf.math.l2_normalize(tf.random.stateless_normal([5, 3], [0, 4]), -1)
    rgb, sigma = field(pts, views)
    pooled = tf.reshape(tf.reduce_mean(tf.reshape(pts, [5, 2, 4, 3]), 2), [-1, 3])
    q_rgb, q_sigma = field.query(pooled, tf.repeat(views, 2, axis=0))
    np.testing.assert_allclose(q_rgb.numpy(), tf.reshape(rgb, [-1, 3]).numpy(), atol=1e-6)
    np.testing.assert_allclose(q_sigma.numpy(), tf.reshape(sigma, [-1]).numpy(), atol=1e-5)
    np.testing.assert_allclose(field.density(pooled).numpy(), q_sigma.numpy(), atol=1e-5)


def test_clip_to_box_matches_brute_force():
    rng = np.random.default_rng(0)
    o = rng.normal(0, 3, (200, 3)).astype(np.float32)
    d = rng.normal(0, 1, (200, 3)).astype(np.float32)
    d[:10, 0] = 0.0  # parallel to a slab
    near, far = np.zeros(200, np.float32), np.full(200, 8.0, np.float32)
    lo, hi = (x.numpy() for x in rays.clip_to_box(o, d, near, far, procedural.AABB))
    t = np.linspace(0, 8, 8001)
    pts = o[:, None] + d[:, None] * t[None, :, None]
    inside = np.all(np.abs(pts) <= 1.5, -1)
    for i in range(200):
        if inside[i].any():
            assert lo[i] == pytest.approx(t[inside[i]].min(), abs=2e-3)
            assert hi[i] == pytest.approx(t[inside[i]].max(), abs=2e-3)
        else:
            assert lo[i] == hi[i] == far[i]


def occ_config(data_dir, run_dir, **train):
    t = dict(run_dir=str(run_dir), batch_size=64, max_steps=4, log_every=1, image_every=0,
             ckpt_every=1)
    t.update(train)
    return Config(data=DataConfig(scene="embedded", data_dir=data_dir, procedural_size=16),
                  model=ModelConfig(netdepth=2, netwidth=16, skips=(), multires=4,
                                    multires_views=2),
                  render=RenderConfig(method="cheaper_occ", n_samples=16, chunk=256,
                                      occ_resolution=16, occ_warmup=1, occ_update_every=1,
                                      occ_update_fraction=0.25),
                  train=TrainConfig(**t))


@pytest.mark.slow
def test_grid_state_is_checkpointed_and_a_resumed_run_equals_a_straight_one(
        tiny_embedded, tmp_path):
    straight = Trainer(occ_config(tiny_embedded, tmp_path / "a"), log=lambda s: None)
    stats = straight.train()
    assert int(straight.grid.refreshes.numpy()) == 4 and stats["grid_points"] > 0
    assert stats["mlp_points"] < 64 * 16  # the grid pruned samples before the MLP
    first = Trainer(occ_config(tiny_embedded, tmp_path / "b"), log=lambda s: None)
    first.train(until=2)  # stopped at step 2 of the same run
    second = Trainer(occ_config(tiny_embedded, tmp_path / "b"), log=lambda s: None)
    assert second.restore() == 2
    np.testing.assert_array_equal(second.grid.occupied.numpy(), first.grid.occupied.numpy())
    np.testing.assert_array_equal(second.grid.estimate.numpy(), first.grid.estimate.numpy())
    assert int(second.grid.refreshes.numpy()) == 2
    second.train()
    np.testing.assert_array_equal(second.grid.occupied.numpy(), straight.grid.occupied.numpy())
    for a, b in zip(straight.trainable_variables, second.trainable_variables):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-6)
    res = second.evaluate("test", with_lpips=False, write=False)
    assert np.isfinite(res["psnr"]) and res["mlp_points_per_image"] < 16 * 16 * 16


def test_cheaper_occ_config_errors_are_one_line():
    with pytest.raises(ConfigError, match="aabb"):
        config_from_flagfile("experiments/configs/lego.flags", ["--aabb=1,2,3"])
    with pytest.raises(ConfigError, match="aabb"):
        config_from_flagfile("experiments/configs/lego.flags", ["--aabb=a,b,c,d,e,f"])
    with pytest.raises(ConfigError, match="occ_resolution"):
        config_from_flagfile("experiments/configs/lego.flags", ["--occ_resolution=0"])
    cfg = config_from_flagfile("experiments/configs/lego.flags", ["--method=cheaper_occ"])
    assert methods.get(cfg.render.method).grid and cfg.render.density_mask
    assert cfg.render.clips_rays and cfg.render.stage_pool_factor("coarse") == 4
    cheaper = config_from_flagfile("experiments/configs/lego.flags", ["--method=cheaper"])
    assert not cheaper.render.clips_rays and not methods.get("cheaper").grid


@pytest.mark.slow
def test_cheaper_occ_trains_on_forward_facing_llff_in_ndc(tmp_path):
    cfg = config_from_flagfile("experiments/configs/fern.flags", [
        f"--data_dir={shared_scene(FERN)}", "--method=cheaper_occ", "--max_steps=3",
        f"--run_dir={tmp_path}", "--netdepth=2", "--netwidth=16", "--multires=4",
        "--batch_size=128", "--occ_warmup=1", "--occ_update_every=1",
        "--occ_resolution=16", "--image_every=0", "--ckpt_every=0"])
    trainer = Trainer(cfg, log=lambda s: None)
    np.testing.assert_array_equal(trainer.aabb, [[-1.5, -1.5, -1], [1.5, 1.5, 1]])
    stats = trainer.train()
    assert np.isfinite(stats["loss"]) and int(trainer.grid.refreshes.numpy()) == 3
    assert 0 < float(trainer.grid.occupied_fraction()) <= 1


@pytest.mark.parametrize("warmup,every", [(0, 16), (1, 1), (200, 16), (3, 4)])
def test_refreshes_due_counts_the_refresh_steps(warmup, every):
    """The count a resumed run checks its grid against (a run killed between a step and
    its refresh makes that refresh on resume)."""
    schedule = OccupancyEstimator(None, warmup=warmup, every=every, fraction=0.1, seed=0)
    due = [schedule.due(s) for s in range(1, 260)]
    for step in range(260):
        assert schedule.due_count(step) == sum(due[:step])


def test_a_scene_without_a_box_asks_for_aabb(tiny_embedded, tmp_path):
    from cheaper_nerf_tf.data import load_scene

    cfg = occ_config(tiny_embedded, tmp_path / "run")
    scene = load_scene(cfg.data)
    scene.aabb = None  # as for a spherified LLFF capture
    with pytest.raises(ConfigError, match="--aabb=xmin,ymin,zmin,xmax,ymax,zmax"):
        Trainer(cfg, scene=scene, log=lambda s: None)
    boxed = cfg.replace(render={"aabb": (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)})
    assert Trainer(boxed, scene=scene, log=lambda s: None).grid.resolution == 16


class _SmoothField:
    """A deterministic field for flat points: rgb = sigmoid(x), sigma = relu(x0 + y + 1)."""

    def query(self, points, viewdirs, **noise):
        return tf.sigmoid(points), tf.nn.relu(points[:, 0] + points[:, 1] + 1.0)


@pytest.mark.parametrize("per_ray", [1, 2, 3])
def test_the_point_budget_merges_kept_points_as_a_naive_loop_does(per_ray):
    rng = np.random.default_rng(per_ray)
    r, p = 6, 8
    z = np.sort(rng.uniform(2, 6, (r, p)), -1).astype(np.float32)
    deltas = rng.uniform(0.1, 0.5, (r, p)).astype(np.float32)
    deltas[0, 3] = 0.0  # an empty interval is never evaluated
    points = rng.uniform(-1.4, 1.4, (r, p, 3)).astype(np.float32)
    grid = occupancy.OccupancyGrid(procedural.AABB, 4)
    grid.set_occupied(rng.uniform(size=grid.num_cells) < 0.6)
    views = tf.math.l2_normalize(tf.constant(rng.normal(size=(r, 3)), tf.float32), -1)
    rays_ = RayBatch(tf.zeros([r, 3]), tf.zeros([r, 3]), views, None, None)
    args = (grid, Intervals(tf.constant(z), tf.constant(deltas), 1), tf.constant(points),
            tf.constant(z), tf.constant(deltas))
    kw = dict(early_stop=0.0, segments=1)

    def evaluated(pruned):
        """(rgb, sigma, z, deltas, evaluated points) of the field at the pruned samples."""
        ev = pruned.evaluate(_SmoothField(), rays_, Noise())
        return ev.rgb, ev.sigma, pruned.z, pruned.deltas, ev.count

    merged = estimators.prune_merged(*args, points_per_ray=per_ray, **kw)
    _, sigma, z_out, d_out, count = evaluated(merged)
    keep = grid.query(tf.constant(points)).numpy() & (deltas > 0)
    m_ref = max(1, min(p, -(-int(keep.sum()) // (r * per_ray))))
    assert int(merged.merge) == m_ref > 1
    want_sigma, want_z, want_d = np.zeros((r, p)), z.copy(), deltas.copy()
    groups = 0
    for i in range(r):
        for g in range(0, p, m_ref):
            cols = [c for c in range(g, min(g + m_ref, p)) if keep[i, c]]
            if not cols:
                continue
            groups += 1
            mean = points[i, cols].mean(0)
            want_sigma[i, g] = max(mean[0] + mean[1] + 1.0, 0.0)
            want_z[i, g:g + m_ref] = z[i, cols].mean()
            want_d[i, g] = deltas[i, cols].sum()
    np.testing.assert_allclose(sigma.numpy(), want_sigma, atol=1e-5)
    np.testing.assert_allclose(z_out.numpy(), want_z, atol=1e-5)
    np.testing.assert_allclose(d_out.numpy(), want_d, atol=1e-5)
    assert int(count) == groups  # one MLP point per group
    assert np.all(np.diff(z_out.numpy(), axis=-1) >= 0)  # still sorted for importance sampling
    # within the budget (m = 1) it is the plain pruning, exactly
    plain = evaluated(estimators.prune(*args, **kw))
    wide = estimators.prune_merged(*args, points_per_ray=p, **kw)
    assert int(wide.merge) == 1 and int(plain[4]) == int(keep.sum())
    for a, b in zip(plain, evaluated(wide)):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    np.testing.assert_array_equal(plain[1].numpy() > 0, keep & (plain[1].numpy() > 0))
    grid.refreshes.assign(1)  # a refreshed grid prunes: the bound is the warm-up's only
    after = estimators.prune_merged(*args, points_per_ray=per_ray, **kw)
    assert int(after.merge) == 1
    for a, b in zip(plain, evaluated(after)):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
