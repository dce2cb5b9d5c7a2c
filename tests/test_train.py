"""Training: smoke runs of both methods, resume, exactness of the mask, no retracing."""

import glob
import json
import os
import re

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.config import Config, DataConfig, RenderConfig
from cheaper_nerf_tf.fields.nerf import NeRFField
from cheaper_nerf_tf.methods import render_config
from cheaper_nerf_tf.rendering import pipeline
from cheaper_nerf_tf.training.trainer import Trainer
from conftest import tiny_config


@pytest.mark.slow
@pytest.mark.parametrize("method", ["vanilla", "cheaper"])
def test_two_step_smoke_training_writes_events_and_checkpoints_and_resumes(
        tiny_embedded, tmp_path, method):
    run = tmp_path / "run"
    logs = []
    trainer = Trainer(tiny_config(tiny_embedded, run, method), log=logs.append)
    stats = trainer.train()
    assert stats["steps_run"] == 2 and int(trainer.step) == 2
    assert np.isfinite(stats["loss"])
    assert glob.glob(str(run / "events.out.tfevents.*"))
    assert os.path.isfile(run / "checkpoints" / "checkpoint")
    with open(run / "config.json") as f:
        assert json.load(f)["render"]["method"] == method
    assert any("step 2/2" in line for line in logs)
    if method == "cheaper":
        assert 0 < stats["composited_fraction"] <= 1
        # 64 rays: 16 coarse samples pooled by 4, 24 fine samples pooled by 4
        assert stats["mlp_points"] == 64 * (16 + 24) / 4

    weights = [v.numpy() for v in trainer.trainable_variables]
    again = Trainer(tiny_config(tiny_embedded, run, method, max_steps=3), log=logs.append)
    assert again.restore() == 2
    for a, b in zip(weights, again.trainable_variables):
        np.testing.assert_array_equal(a, b.numpy())
    assert again.train()["steps_run"] == 1 and int(again.step) == 3
    assert any("resumed" in line and "step 2" in line for line in logs)


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_resumed_run_equals_uninterrupted_run(tiny_embedded, tmp_path):
    """A killed run loses nothing but the steps since its checkpoint: same weights."""
    straight = Trainer(tiny_config(tiny_embedded, tmp_path / "a", max_steps=4,
                                   image_every=0), log=lambda s: None)
    straight.train()
    # stopped at step 2 of the same 4-step run (its learning rate decays over max_steps)
    first = Trainer(tiny_config(tiny_embedded, tmp_path / "b", max_steps=4, image_every=0),
                    log=lambda s: None)
    first.train(until=2)
    second = Trainer(tiny_config(tiny_embedded, tmp_path / "b", max_steps=4, image_every=0),
                     log=lambda s: None)
    second.train()
    for a, b in zip(straight.trainable_variables, second.trainable_variables):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_evaluate_writes_metrics_json(tiny_embedded, tmp_path):
    trainer = Trainer(tiny_config(tiny_embedded, tmp_path / "run", max_steps=1,
                                  image_every=0), log=lambda s: None)
    trainer.train()
    res = trainer.evaluate("test", with_lpips=False)
    with open(tmp_path / "run" / "metrics.json") as f:
        saved = json.load(f)
    assert saved["split"] == "test" and saved["num_images"] == 2 == len(saved["per_image"])
    assert saved["psnr"] == pytest.approx(res["psnr"])
    assert os.path.isfile(tmp_path / "run" / "eval_test" / "000_rgb.png")


def _loss_and_grads(field, cfg, batch):
    with tf.GradientTape() as tape:
        out = pipeline.render_rays(field, None, batch, 2.0, 6.0, tf.ones(3), cfg).coarse
        loss = tf.reduce_mean(tf.square(out.rgb - batch["rgb"]))
    return out, loss, tape.gradient(loss, field.trainable_variables)


def _random_batch(seed, n=128):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = 4 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = -o / 4 + rng.normal(0, 0.1, (n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    f = lambda x: tf.constant(x, tf.float32)  # noqa: E731
    return {"origins": f(o), "directions": f(d), "viewdirs": f(d), "rgb": f(rng.random((n, 3)))}


def test_mask_with_pool_factor_one_equals_vanilla_including_gradients():
    field = NeRFField(depth=4, width=32, skips=(2,), multires=4, multires_views=2)
    field.build_for(32)
    batch = _random_batch(0)
    vanilla = render_config(method="vanilla", n_samples=32, perturb=False)
    masked = render_config(method="cheaper", n_samples=32, perturb=False, pool_factor=1)
    out_v, loss_v, grads_v = _loss_and_grads(field, vanilla, batch)
    out_m, loss_m, grads_m = _loss_and_grads(field, masked, batch)
    kept = int(out_m.composited)
    assert 0 < kept < 128 * 32, "the test needs some samples with sigma == 0"
    for k in ("rgb", "depth", "acc"):
        np.testing.assert_allclose(getattr(out_m, k).numpy(), getattr(out_v, k).numpy(), rtol=1e-5, atol=1e-6)
    assert float(loss_m) == pytest.approx(float(loss_v), rel=1e-6)
    for gv, gm, var in zip(grads_v, grads_m, field.trainable_variables):
        np.testing.assert_allclose(gm.numpy(), gv.numpy(), rtol=1e-4, atol=1e-7,
                                   err_msg=var.path)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cheaper", "cheaper_occ"])
def test_train_step_does_not_retrace_across_batches(tiny_embedded, tmp_path, method):
    """Kept-point counts change every batch (mask, grid): shapes are dynamic, one trace."""
    trainer = Trainer(tiny_config(tiny_embedded, tmp_path / "run", method),
                      log=lambda s: None)
    step = trainer.make_train_step()
    for seed in range(3):
        batch = _random_batch(seed, n=64)
        step(batch)
    assert step.experimental_get_tracing_count() == 1
    render = trainer.make_chunk_renderer()
    for n in (100, 37):
        b = _random_batch(n, n)
        render(b["origins"], b["directions"], b["viewdirs"])
    assert render.experimental_get_tracing_count() == 1


def test_cheaper_config_rejects_indivisible_sample_counts():
    from cheaper_nerf_tf.errors import ConfigError

    cfg = Config(render=RenderConfig(method="cheaper", n_samples=30, pool_factor=4))
    with pytest.raises(ConfigError, match="n_samples=30 is not divisible by --pool_factor=4"):
        cfg.validate()
    Config(render=RenderConfig(method="vanilla", n_samples=30)).validate()


def test_all_flagfiles_parse_into_valid_configs():
    from cheaper_nerf_tf.cli.flags import config_from_flagfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    files = sorted(glob.glob(os.path.join(root, "experiments", "configs", "*.flags")))
    scenes = {os.path.basename(f)[:-len(".flags")] for f in files}
    assert {"drums", "lego", "fern", "flower", "embedded"} <= scenes
    for path in files:
        for method in ("vanilla", "cheaper", "cheaper_occ"):
            cfg = config_from_flagfile(path, [f"--method={method}", "--max_steps=7"])
            assert cfg.render.method == method and cfg.train.max_steps == 7  # CLI beats file
            assert cfg.data.scene == os.path.basename(path)[:-len(".flags")]


def test_a_scenes_method_flagfile_sets_that_method_alone():
    """experiments/configs/<scene>/<method>.flags: read after the scene's by make's run
    commands for that method only; the method's own defaults hold elsewhere."""
    import subprocess

    from cheaper_nerf_tf import methods
    from cheaper_nerf_tf.cli.flags import config_from_flagfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    configs = os.path.join(root, "experiments", "configs")
    found = sorted(glob.glob(os.path.join(configs, "*", "*.flags")))
    assert found
    for path in found:
        scene, method = os.path.basename(os.path.dirname(path)), os.path.basename(path)[:-6]
        assert method in methods.names() and os.path.isfile(os.path.join(configs, f"{scene}.flags"))
    scene_file = os.path.join(configs, "embedded.flags")
    with_file = config_from_flagfile(scene_file, [
        f"--flagfile={os.path.join(configs, 'embedded', 'vanilla.flags')}", "--method=vanilla"])
    assert with_file.train.lrate == 1e-3
    assert config_from_flagfile(scene_file, ["--method=vanilla"]).train.lrate == 5e-4
    assert config_from_flagfile(scene_file, ["--method=cheaper_hash"]).train.lrate == 1e-2
    plans = {m: subprocess.run(["make", "-n", "train", "SCENE=embedded", f"METHOD={m}"],
                               cwd=root, capture_output=True, text=True).stdout
             for m in ("vanilla", "cheaper_hash")}
    assert "--flagfile=experiments/configs/embedded/vanilla.flags" in plans["vanilla"]
    assert "configs/embedded/" not in plans["cheaper_hash"]
    # a scene kind's method: the LLFF flagfiles name cheaper_prop, the rest keep
    # cheaper_hash, and METHOD= beats both
    plan = {args: subprocess.run(["make", "-n", "train", *args], cwd=root,
                                 capture_output=True, text=True).stdout
            for args in [("SCENE=fern",), ("SCENE=lego",), ("SCENE=fern", "METHOD=vanilla")]}
    assert "--flagfile=experiments/configs/fern/cheaper_prop.flags --method=cheaper_prop" in \
        plan[("SCENE=fern",)]
    assert "--method=cheaper_hash" in plan[("SCENE=lego",)]
    assert "--method=vanilla" in plan[("SCENE=fern", "METHOD=vanilla")]
    assert "cheaper_prop" not in plan[("SCENE=fern", "METHOD=vanilla")]
    fern = config_from_flagfile(os.path.join(configs, "fern.flags"), [
        f"--flagfile={os.path.join(configs, 'fern', 'cheaper_prop.flags')}"])
    assert (fern.render.method, fern.render.n_samples) == ("cheaper_prop", 48)


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_train_entry_point_trains_resumes_and_reports(tmp_path):
    """`make train` in miniature: the absl entry point with the embedded flagfile."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "-m", "cheaper_nerf_tf.cli.train",
           "--flagfile=experiments/configs/embedded.flags", "--method=cheaper",
           f"--data_dir={tmp_path / 'scene'}", "--procedural_size=16", "--netwidth=16",
           "--netdepth=2", "--batch_size=64", "--max_steps=2", "--log_every=1",
           f"--run_dir={tmp_path / 'run'}", "--image_every=0"]
    first = subprocess.run(cmd, capture_output=True, text=True, cwd=root, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "step 2/2" in first.stdout and "held-out test views: PSNR" in first.stdout
    assert (tmp_path / "run" / "final_views" / "000_rgb.png").is_file()
    again = subprocess.run(cmd[:-3] + ["--max_steps=3", f"--run_dir={tmp_path / 'run'}",
                                       "--image_every=0"],
                           capture_output=True, text=True, cwd=root, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "resumed from" in again.stdout and "at step 2" in again.stdout
    assert "step 3/3" in again.stdout
    # the figure make train prints is make eval's: the same views, at full size
    printed = re.search(r"held-out test views: PSNR ([\d.]+) dB, SSIM ([\d.]+) over (\d+) "
                        r"views at full size \(16x16\)", again.stdout)
    assert printed, again.stdout[-2000:]
    ev = subprocess.run([sys.executable, "-m", "cheaper_nerf_tf.cli.evaluate", *cmd[3:-3],
                         f"--run_dir={tmp_path / 'run'}"],
                        capture_output=True, text=True, cwd=root, timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    scored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert scored["step"] == 3 and scored["size"] == [16, 16]
    assert (f"{scored['psnr']:.2f}", f"{scored['ssim']:.3f}", scored["num_images"]) == (
        printed.group(1), printed.group(2), int(printed.group(3)))
    # every 8th of the embedded scene's 200 test views
    assert scored["num_images"] == 25
    assert set(np.diff([p["index"] for p in scored["per_image"]])) == {8}


def test_slow_steps_still_print_progress(tiny_embedded, tmp_path, monkeypatch):
    """A line at least every QUIET_SECONDS even when log_every is far away (here 0 s:
    every step), so a full-size run never goes silent for a minute."""
    from cheaper_nerf_tf.training import hooks

    monkeypatch.setattr(hooks, "QUIET_SECONDS", 0.0)
    logs = []
    Trainer(tiny_config(tiny_embedded, tmp_path / "run", max_steps=3, log_every=100,
                        image_every=0, ckpt_every=0), log=logs.append).train()
    assert [m.split()[1] for m in logs if m.startswith("step ")] == ["1/3", "2/3", "3/3"]


def test_heldout_psnr_is_scored_at_full_size_never_on_the_preview(tiny_embedded, tmp_path):
    from cheaper_nerf_tf.data import load_scene
    from cheaper_nerf_tf.evaluation import metrics
    from cheaper_nerf_tf.training import hooks, summaries

    scene = load_scene(DataConfig(scene="embedded", data_dir=tiny_embedded, procedural_size=16))
    sizes = []

    def render(c2w, camera):  # a flat grey render at the camera's size
        sizes.append(camera.height)
        return {"rgb": np.full((camera.height, camera.width, 3), 0.5, np.float32),
                "depth": np.zeros((camera.height, camera.width), np.float32),
                "acc": np.ones((camera.height, camera.width), np.float32)}

    writer = tf.summary.create_file_writer(str(tmp_path))
    hook = hooks.HeldoutImages(writer, 1, render, scene, scene.downscaled(2),
                               lambda d: d, pace=lambda: 1e12)
    hook.since -= 1.0  # a second of training since the start: a full-size render fits
    hook.after_step(hooks.StepInfo(1, {}, 1))
    writer.flush()
    assert sizes == [8, 16]  # the preview, then the same view at full size for its PSNR
    values = [v.simple_value if v.HasField("simple_value") else float(tf.make_ndarray(v.tensor))
              for path in glob.glob(str(tmp_path / "events*"))
              for e in tf.compat.v1.train.summary_iterator(path)
              for v in e.summary.value if v.tag == "heldout/psnr"]
    full = metrics.psnr(np.full((16, 16, 3), 0.5, np.float32),
                        scene.images[summaries.heldout_index(scene)])
    assert values == [pytest.approx(full, abs=1e-4)]
    # no pace known yet: the preview alone, and no PSNR at all
    sizes.clear()
    hooks.HeldoutImages(writer, 1, render, scene, scene.downscaled(2), lambda d: d,
                        pace=lambda: None).after_step(hooks.StepInfo(1, {}, 1))
    assert sizes == [8]


def test_train_reports_every_steps_mean_not_its_last_windows(tiny_embedded, tmp_path):
    """The benchmark's MLP points a step: the mean over the call's steps (the logged
    window's mean covers the last window only, whose length depends on the time)."""
    cfg = tiny_config(tiny_embedded, tmp_path / "run", "cheaper_occ", max_steps=6,
                      log_every=4, image_every=0, ckpt_every=0
                      ).replace(render={"occ_warmup": 2, "occ_update_every": 1})
    trainer = Trainer(cfg, log=lambda s: None)
    seen, make = [], trainer.make_train_step

    def recording():
        fn = make()

        def step(batch):
            out = fn(batch)
            seen.append(float(out.mlp_points))
            return out
        return step

    trainer.make_train_step = recording
    stats = trainer.train()
    assert len(seen) == 6 and len(set(seen)) > 1  # the grid changes the points
    assert stats["mean_mlp_points"] == pytest.approx(np.mean(seen))
    assert stats["mlp_points"] == pytest.approx(np.mean(seen[4:]))  # the last window's
