"""Settings chosen for the run: --precision=auto and the learning-rate decay scaled to
max_steps."""

import json

import numpy as np
import pytest

from cheaper_nerf_tf import precision
from cheaper_nerf_tf.builders import lr_schedule
from cheaper_nerf_tf.config import Config, RenderConfig, TrainConfig
from cheaper_nerf_tf.train_lib import Trainer
from test_train import tiny_config


def cfg_of(method="vanilla", batch=1024, **render):
    r = dict(method=method, n_samples=64, n_importance=0)
    r.update(render)
    return Config(render=RenderConfig(**r), train=TrainConfig(batch_size=batch))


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


def test_cpu_flags_are_read_from_cpuinfo():
    with open("/proc/cpuinfo") as f:
        flags = next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
    expect = ("AMX-BF16" if "amx_bf16" in flags
              else "AVX512-BF16" if "avx512_bf16" in flags else None)
    assert precision.cpu_bf16() == expect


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
    schedule = lr_schedule(Config(train=t))
    np.testing.assert_allclose(float(schedule(20000)), 5e-4 * 0.1 ** 0.4, rtol=1e-5)
    np.testing.assert_allclose(float(schedule(0)), 5e-4, rtol=1e-6)
    assert TrainConfig(max_steps=20000, lrate_decay_steps=250000).decay_steps == 250000
    short = lr_schedule(Config(train=TrainConfig(max_steps=1000)))
    np.testing.assert_allclose(float(short(2500)), 5e-5, rtol=1e-5)
