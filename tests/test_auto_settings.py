"""Settings chosen for the run: --precision=auto and the learning-rate decay scaled to
max_steps."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.config import Config, RenderConfig, TrainConfig
from cheaper_nerf_tf.methods.optimizers import lr_schedule
from cheaper_nerf_tf.training import devices, precision
from cheaper_nerf_tf.training.trainer import Trainer
from conftest import tiny_config


def cfg_of(method="vanilla", batch=1024, **render):
    r = dict(method=method, n_samples=64, n_importance=0)
    r.update(render)
    return methods.resolve(Config(render=RenderConfig(**r), train=TrainConfig(batch_size=batch)))


def test_expected_points_follow_each_method():
    assert precision.expected_points(cfg_of("vanilla")) == 1024 * 64
    assert precision.expected_points(cfg_of("cheaper")) == 1024 * 16
    assert precision.expected_points(cfg_of("vanilla", n_importance=128)) == 1024 * (64 + 192)
    # the grid prunes most pooled points; the marcher is bounded by points_per_ray
    assert precision.expected_points(cfg_of("cheaper_occ")) == pytest.approx(
        1024 * 16 * precision.GRID_KEEP)
    assert precision.expected_points(cfg_of("cheaper_occ", render_step=-1)) == 1024 * 16


@pytest.mark.parametrize("chip,method,want", [
    (None, "vanilla", "float32"),
    ("AMX-BF16", "vanilla", "mixed_bfloat16"),
    ("AMX-BF16", "cheaper", "mixed_bfloat16"),
    ("AMX-BF16", "cheaper_occ", "float32"),  # 2.5k points: bfloat16 measured slower
])
def test_auto_precision_needs_the_chip_and_enough_work(monkeypatch, chip, method, want):
    monkeypatch.setattr(precision, "cpu_bf16", lambda: chip)
    monkeypatch.setattr(precision.tf.config, "list_physical_devices", lambda kind=None: [])
    policy, why = precision.resolve(cfg_of(method))
    assert policy == want and why
    if chip and want == "float32":
        assert str(precision.MIN_POINTS) in why


def test_cheaper_occ_warm_up_is_bfloat16_where_it_evaluates_enough(monkeypatch):
    """The unpruned warm-up (16384 points for 1024 rays) pays in bfloat16; a bounded
    one, the marcher, a method without a grid or a run already in bfloat16 do not ask."""
    monkeypatch.setattr(precision, "cpu_bf16", lambda: "AMX-BF16")
    monkeypatch.setattr(precision.tf.config, "list_physical_devices", lambda kind=None: [])
    assert precision.warmup_policy(cfg_of("cheaper_occ"), "float32") == "mixed_bfloat16"
    assert precision.warmup_policy(cfg_of("cheaper_occ", points_per_ray=4), "float32") is None
    assert precision.warmup_policy(cfg_of("cheaper_occ", render_step=-1), "float32") is None
    assert precision.warmup_policy(cfg_of("cheaper_occ", occ_warmup=0), "float32") is None
    assert precision.warmup_policy(cfg_of("cheaper"), "float32") is None
    assert precision.warmup_policy(cfg_of("cheaper_occ"), "mixed_bfloat16") is None
    monkeypatch.setattr(precision, "cpu_bf16", lambda: None)
    assert precision.warmup_policy(cfg_of("cheaper_occ"), "float32") is None


def test_warm_up_steps_run_in_bfloat16_and_the_rest_in_float32(tiny_embedded, tmp_path,
                                                               monkeypatch):
    """Steps 1..occ_warmup train in bfloat16, later ones in float32; outside training
    (and for rendering, even mid-warm-up) the MLP is in the run's policy."""
    monkeypatch.setattr(precision, "cpu_bf16", lambda: "AMX-BF16")
    cfg = tiny_config(tiny_embedded, tmp_path / "run", "cheaper_occ", precision="auto",
                      batch_size=2048, max_steps=5, image_every=0, ckpt_every=0,
                      log_every=100).replace(render={"occ_warmup": 3})
    trainer = Trainer(cfg, log=lambda s: None)
    assert trainer.cfg.train.precision == "float32"
    assert trainer.policy.warm_policy == "mixed_bfloat16"
    seen = []
    make = trainer.make_train_step

    def recording():
        fn = make()

        def step(batch):
            seen.append(trainer.coarse.mlp.hidden[0].compute_dtype)
            return fn(batch)
        return step

    trainer.make_train_step = recording
    trainer.train(until=2)
    assert seen == ["bfloat16"] * 2
    assert trainer.coarse.mlp.hidden[0].compute_dtype == "float32"
    pose = trainer.scene.poses[0]
    rgb = trainer.render_image(pose)["rgb"]
    reference = Trainer(cfg.replace(train={"precision": "float32"}), log=lambda s: None)
    assert reference.restore() == 2 and reference.policy.warm_policy is None
    np.testing.assert_array_equal(reference.render_image(pose)["rgb"], rgb)
    trainer.train()
    assert seen == ["bfloat16"] * 3 + ["float32"] * 2
    assert int(trainer.grid.refreshes.numpy()) == 1


def test_cpu_flags_are_read_from_cpuinfo():
    with open("/proc/cpuinfo") as f:
        flags = next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
    expect = ("AMX-BF16" if "amx_bf16" in flags
              else "AVX512-BF16" if "avx512_bf16" in flags else None)
    assert precision.cpu_bf16() == expect


@pytest.mark.skipif(not shutil.which("lscpu"), reason="no lscpu to compare with")
def test_the_cpu_model_is_the_one_lscpu_shows():
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((ln.split(":", 1)[1].strip() for ln in out.splitlines()
                  if ln.startswith("Model name")), None)
    if model is None:
        pytest.skip("lscpu shows no model name here")
    assert devices.cpu_info()[0] == model


@pytest.mark.parametrize("flags, isa, unit", [
    (["sse2", "avx2", "fma"], "AVX2+FMA", "no bfloat16 unit"),
    (["avx2", "fma", "avx512f", "avx512_bf16"], "AVX-512", "AVX512-BF16"),
    (["avx512f", "avx512_bf16", "amx_bf16"], "AVX-512", "AMX-BF16")])
def test_the_device_line_names_the_cpu_its_isa_and_its_bfloat16_unit(monkeypatch, flags, isa,
                                                                     unit):
    """The model name alone does not tell an AVX2-only EPYC from an AVX-512 one: the line
    carries the family and model numbers and the widest vector ISA too."""
    monkeypatch.setattr(devices, "cpu_info", lambda: ("AMD EPYC 7B13", flags))
    monkeypatch.setattr(devices, "cpu_family", lambda: "family 25 model 1")
    monkeypatch.setattr(devices.tf.config, "list_physical_devices", lambda kind=None: [])
    assert devices.describe() == (f"CPU (AMD EPYC 7B13, family 25 model 1, {isa}, "
                                  f"{os.cpu_count()} cores, {unit})")
    assert devices.cpu_kind() == f"AMD EPYC 7B13, family 25 model 1, {isa}, {unit}"


def test_this_cpus_family_is_read_as_lscpu_shows_it():
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    fields = {ln.split(":", 1)[0].strip(): ln.split(":", 1)[1].strip()
              for ln in out.splitlines() if ":" in ln}
    if "CPU family" not in fields or "Model" not in fields:
        pytest.skip("lscpu shows no family here")
    assert devices.cpu_family() == f"family {fields['CPU family']} model {fields['Model']}"


def test_auto_is_resolved_logged_and_written_to_config_json(tiny_embedded, tmp_path,
                                                            monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16", lambda: "AMX-BF16")
    run = tmp_path / "run"
    logs = []
    cfg = tiny_config(tiny_embedded, run, precision="auto", batch_size=1024)
    trainer = Trainer(cfg, log=logs.append)
    assert trainer.cfg.train.precision == "mixed_bfloat16"
    assert trainer.coarse.dtype_policy.name == "mixed_bfloat16"
    assert any(line.startswith("--precision=auto: mixed_bfloat16") for line in logs)
    trainer.train(until=1)
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["precision"] == "mixed_bfloat16"
    assert saved["precision_choice"].startswith("--precision=auto: mixed_bfloat16 (AMX-BF16")
    # the same flags resume it (the choice is the same on the same machine)
    again = Trainer(cfg, log=logs.append)
    assert again.restore() == 1


def test_learning_rate_decays_over_the_run_unless_set():
    t = TrainConfig(max_steps=20000, lrate=5e-4)
    assert t.decay_steps == 50000
    schedule = lr_schedule(t.lrate, Config(train=t))
    np.testing.assert_allclose(float(schedule(20000)), 5e-4 * 0.1 ** 0.4, rtol=1e-5)
    np.testing.assert_allclose(float(schedule(0)), 5e-4, rtol=1e-6)
    assert TrainConfig(max_steps=20000, lrate_decay_steps=250000).decay_steps == 250000
    short = lr_schedule(5e-4, Config(train=TrainConfig(max_steps=1000)))
    np.testing.assert_allclose(float(short(2500)), 5e-5, rtol=1e-5)


def test_a_run_builds_from_a_setup_resolved_once_before_it(tiny_embedded, tmp_path,
                                                          monkeypatch):
    """setup.resolve leaves nothing to decide (method defaults, precision, kernels, the
    hash field's finest level) and says each auto choice once; a Run given the RunSetup
    only builds: it never resolves again."""
    from cheaper_nerf_tf.training import run as run_module
    from cheaper_nerf_tf.training import setup

    cfg = tiny_config(tiny_embedded, tmp_path / "run", "cheaper_hash", precision="auto")
    cfg = cfg.replace(render={"kernels": "auto", "n_importance": 0})
    lines = []
    s = setup.resolve(cfg, log=lines.append)
    assert s.cfg.train.precision in ("float32", "mixed_bfloat16")
    assert s.cfg.render.kernels in ("native", "tf")
    assert s.cfg.render.pool_factor == 1 and s.cfg.render.occ_warmup == 64  # the method's
    assert s.cfg.hash.hash_max_res == 512  # for_scene: the embedded scene's box
    assert s.aabb is not None and s.scene.height == 16
    assert sum(line.startswith("--precision=auto") for line in lines) == 1
    monkeypatch.setattr(run_module, "resolve", lambda *a, **k: 1 / 0)
    trainer = Trainer(s, log=lines.append)
    assert trainer.cfg is s.cfg and trainer.scene is s.scene
    assert sum(line.startswith("--precision=auto") for line in lines) == 1
