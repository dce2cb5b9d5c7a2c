"""Unbounded scenes: the contraction against float64, the piecewise spacing, what a 360
scene's kind decides, and a procedural 360 capture that trains (fields/contraction.py,
rendering/proposal.py's Spacing, methods/kinds.py, data/procedural_360.py)."""
import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.config import Config, DataConfig, RenderConfig, TrainConfig
from cheaper_nerf_tf.data import load_scene, procedural_360
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.fields.contraction import contract, contract_np
from cheaper_nerf_tf.methods import kinds
from cheaper_nerf_tf.rendering.proposal import Spacing


def _points(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return d * np.exp(rng.uniform(-3, 7, (n, 1)))  # norms from 0.05 to ~1000


@pytest.mark.parametrize("kind", ["linf", "l2"])
def test_contraction_matches_float64_and_stays_in_its_box(kind):
    x = _points()
    got = contract(tf.constant(x, tf.float32), kind).numpy()
    want = contract_np(x, kind)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    n = np.abs(got).max(-1) if kind == "linf" else np.linalg.norm(got, axis=-1)
    assert n.max() < 2.0
    inside = (np.abs(x).max(-1) if kind == "linf" else np.linalg.norm(x, axis=-1)) <= 1
    np.testing.assert_array_equal(got[inside], x[inside].astype(np.float32))
    # far things crowd towards the shell: at distance d, norm 2 - 1/d
    far = np.array([[1000.0, 0.0, 0.0]])
    assert np.abs(contract_np(far, kind)).max() == pytest.approx(2 - 1e-3)


@pytest.mark.parametrize("kind", ["linf", "l2"])
def test_contraction_is_continuous_with_an_identity_jacobian_at_the_unit_norm(kind):
    rng = np.random.default_rng(1)
    u = rng.normal(size=(50, 3))
    u /= (np.abs(u).max(-1, keepdims=True) if kind == "linf"
          else np.linalg.norm(u, axis=-1, keepdims=True))
    eps = 1e-6
    inner, outer = contract_np(u * (1 - eps), kind), contract_np(u * (1 + eps), kind)
    np.testing.assert_allclose(inner, outer, atol=1e-5)
    # the Jacobian just outside the unit norm (central differences in float64) is I
    for p in u[:10] * (1 + 1e-4):
        jac = np.stack([(contract_np(p + h, kind) - contract_np(p - h, kind)) / 2e-7
                        for h in np.eye(3) * 1e-7], -1)
        np.testing.assert_allclose(jac, np.eye(3), atol=2e-3)


@pytest.mark.parametrize("kind", ["linf", "l2"])
def test_contraction_gradients_match_float64_differences_and_stay_finite(kind):
    x = np.concatenate([_points(200, 2), np.zeros((1, 3)), [[1e7, 0, 0]]])
    xt = tf.constant(x, tf.float32)
    with tf.GradientTape() as tape:
        tape.watch(xt)
        y = tf.reduce_sum(contract(xt, kind) * tf.constant([1.0, 2.0, 3.0]))
    g = tape.gradient(y, xt).numpy()
    assert np.all(np.isfinite(g))
    w = np.array([1.0, 2.0, 3.0])
    for i in range(0, 200, 20):
        if abs(np.abs(x[i]).max() - 1) < 1e-3:
            continue
        h = 1e-6 * max(1.0, np.linalg.norm(x[i]))
        num = [((contract_np(x[i] + e * h, kind) - contract_np(x[i] - e * h, kind)) @ w)
               / (2 * h) for e in np.eye(3)]
        np.testing.assert_allclose(g[i], num, rtol=2e-3, atol=1e-6)


def test_piecewise_spacing_is_linear_near_and_in_disparity_far():
    sp = Spacing("piecewise")
    near, far = tf.constant([0.05, 0.05]), tf.constant([1000.0, 1000.0])
    lo, hi = sp.span(near, far)
    s = tf.linspace(0.0, 1.0, 201)[None] * tf.ones([2, 1])
    t = sp.to_t(s, near, far).numpy()
    np.testing.assert_allclose(t[:, 0], 0.05, rtol=1e-6)
    np.testing.assert_allclose(t[:, -1], 1000.0, rtol=1e-3)
    assert np.all(np.diff(t, axis=-1) > 0)
    # g(t): t/2 below 1, 1 - 1/(2t) beyond: with g(near) = 0.025, g(far) = 0.9995
    g = np.where(t < 1, t / 2, 1 - 1 / (2 * t))
    np.testing.assert_allclose((g - 0.025) / (0.9995 - 0.025), s.numpy(), atol=1e-5)
    assert 0.45 < np.mean(t[0] <= 1.0) < 0.52  # about half the even samples before t = 1
    linear = Spacing("linear")
    assert linear.span(near, far)[1] is far and linear.to_t(s, near, far) is s


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return procedural_360.write_capture(str(tmp_path_factory.mktemp("capture")))


def test_a_360_scene_fills_what_its_kind_decides_and_refuses_bounded_methods(capture):
    scene = load_scene(DataConfig(scene="custom", data_dir=capture), log=lambda s: None)
    cfg = kinds.kind_defaults(Config(render=RenderConfig(method="cheaper_prop",
                                                         ray_clip="aabb")), scene)
    assert (cfg.render.contraction, cfg.render.spacing, cfg.render.ray_clip) == (
        "linf", "piecewise", "none")
    assert cfg.train.distortion == 0.002 and cfg.proposal.prop_samples == (128, 64)
    assert cfg.render.near_scaling and cfg.render.near_scaling_reach == 0.25
    assert cfg.train.appearance and cfg.model.raw_noise_std == 0.0
    assert cfg.train.empty_near == kinds.UNBOUNDED["train"]["empty_near"] > 0
    typed = kinds.kind_defaults(Config(render=RenderConfig(method="cheaper_prop"),
                                       train=TrainConfig(distortion=0.0)), scene)
    assert typed.train.distortion == 0.0  # what is typed stays
    with pytest.raises(ConfigError, match="360 scene.*cheaper_prop"):
        kinds.kind_defaults(Config(render=RenderConfig(method="cheaper_hash")), scene)


@pytest.mark.heavy
def test_a_procedural_360_capture_trains_in_contracted_space(tmp_path):
    from cheaper_nerf_tf.cli import flags as cli_flags
    from cheaper_nerf_tf.training import setup
    from cheaper_nerf_tf.training.trainer import Trainer

    # enough views that held-out ones are seen (24 of 64x48 left it fitting each photo
    # with density on the near plane: 13.5 dB held out, 22.7 on its own photos)
    capture = procedural_360.write_capture(str(tmp_path / "capture"), n_views=48, width=96,
                                           height=72)
    cfg = cli_flags.config_from_flagfile("experiments/configs/custom.flags", [
        "--flagfile=experiments/configs/custom/cheaper_prop.flags",
        f"--data_dir={capture}", f"--run_dir={tmp_path / 'run'}", "--max_steps=300",
        "--batch_size=256", "--n_samples=16", "--prop_samples=32,16", "--hash_log2_size=12",
        "--hash_max_res=64", "--image_every=0", "--ckpt_every=0", "--log_every=60",
        ])
    lines = []
    rs = setup.resolve(cfg, log=lines.append)
    assert rs.scene.kind == "360" and rs.cfg.render.contraction == "linf"
    assert rs.cfg.model.raw_noise_std == 0.0
    trainer = Trainer(rs, log=lines.append)
    trainer.train()
    assert trainer.coarse.contraction == "linf"
    assert all(net.contraction == "linf" for net in trainer.sampler.nets)
    metrics = trainer.evaluate("test", with_lpips=False, write=False)
    # the ball and the far shell on the held-out views: a flat colour scores about 11 dB;
    # 48 views of 96x72 read 25.0 (their own photos 25.2) after 300 steps
    assert metrics["psnr"] > 20.0, metrics
    # and the ball where it is: its front about 0.75 from a camera on the normalised
    # ring of radius 1 (in 300 steps the far shell is painted at about 1, not at 15)
    view = trainer.render_image(rs.scene.poses[rs.scene.splits["test"][0]])
    assert 0.5 < np.median(view["depth"][30:42, 42:54]) < 1.0


def test_near_camera_scaling_leaves_values_and_scales_gradients_by_distance_squared():
    from cheaper_nerf_tf.rendering.regularizers import near_camera_scale, scale_gradient

    d = tf.constant([0.0, 0.1, 0.5, 1.0, 3.0])
    np.testing.assert_allclose(near_camera_scale(d).numpy(), [0.0, 0.01, 0.25, 1.0, 1.0])
    # --near_scaling_reach: the same curve within that distance of the camera
    np.testing.assert_allclose(near_camera_scale(d, 0.5).numpy(), [0.0, 0.04, 1.0, 1.0, 1.0],
                               rtol=1e-6)
    x = tf.constant([1.0, 2.0, 3.0, 4.0, 5.0])
    with tf.GradientTape() as tape:
        tape.watch(x)
        y = scale_gradient(x * x, near_camera_scale(d))
        total = tf.reduce_sum(y)
    np.testing.assert_array_equal(y.numpy(), (x * x).numpy())
    np.testing.assert_allclose(tape.gradient(total, x).numpy(),
                               2 * x.numpy() * [0.0, 0.01, 0.25, 1.0, 1.0], rtol=1e-6)


@pytest.mark.heavy
def test_the_empty_near_penalty_clears_the_stretch_before_the_near_bound(tmp_path):
    """Trained a few dozen steps with and without --empty_near, the field keeps less
    density in the stretch [0, near) of the training cameras' rays with it."""
    import tensorflow as tf

    from cheaper_nerf_tf.cli import flags as cli_flags
    from cheaper_nerf_tf.rendering.regularizers import skipped_optical_depth
    from cheaper_nerf_tf.training import setup
    from cheaper_nerf_tf.training.trainer import Trainer

    capture = procedural_360.write_capture(str(tmp_path / "capture"), n_views=16, width=48,
                                           height=36)
    depths = {}
    for weight in (0.0, 0.1):
        cfg = cli_flags.config_from_flagfile("experiments/configs/custom.flags", [
            "--flagfile=experiments/configs/custom/cheaper_prop.flags",
            f"--data_dir={capture}", f"--run_dir={tmp_path / f'run{weight}'}",
            "--max_steps=40", "--batch_size=128", "--n_samples=8", "--prop_samples=16,8",
            "--hash_log2_size=10", "--hash_max_res=32", "--image_every=0", "--ckpt_every=0",
            "--log_every=40", f"--empty_near={weight}"])
        rs = setup.resolve(cfg, log=lambda s: None)
        trainer = Trainer(rs, log=lambda s: None)
        trainer.train()
        poses = rs.scene.poses[rs.scene.splits["train"]]
        o = tf.constant(poses[:, :3, 3], tf.float32)
        d = tf.constant(-poses[:, :3, 2], tf.float32)  # each camera's axis
        near = tf.fill([len(poses)], float(rs.scene.near))
        depths[weight] = float(tf.reduce_mean(skipped_optical_depth(
            trainer.coarse.density, o, d, near, 64, tf.constant([0, 1]))))
    assert np.isfinite(list(depths.values())).all()
    assert depths[0.1] < 0.5 * depths[0.0], depths
