"""A stage that stops learning says so: the StageMonitor's rules, a stage forced dead in
a real run, and the default fine network's size."""

import numpy as np
import pytest

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.cli.flags import config_from_flagfile
from cheaper_nerf_tf.training.summaries import StageMonitor
from cheaper_nerf_tf.training.trainer import Trainer
from conftest import tiny_config


def feed(monitor, steps, psnr, kept):
    """Run the monitor over steps; psnr(s, step) and kept(s, step) give each stage's values."""
    lines = []
    for step in range(1, steps + 1):
        lines += monitor.update(step, {s: psnr(s, step) for s in monitor.stages},
                                {s: kept(s, step) for s in monitor.stages})
    return lines


def test_a_dead_stage_is_reported_once_after_patience_steps():
    m = StageMonitor(["coarse", "fine"], patience=50)
    lines = feed(m, 120, lambda s, t: 9.2 if s == "fine" else 10 + t / 10,
                 lambda s, t: 0.0 if s == "fine" else 0.5)
    dead = [line for line in lines if "density has been 0" in line]
    assert len(dead) == 1 and dead[0].startswith("step 50:") and "fine" in dead[0]
    assert "--netwidth_fine=0" in dead[0]  # the hint that fixes the embedded case
    assert not any("stalled" in line or "coarse stage" in line for line in lines)


def test_a_stalled_stage_is_reported_while_another_improves():
    m = StageMonitor(["coarse", "fine"], patience=40)
    lines = feed(m, 100, lambda s, t: 9.2 + 0.01 * np.sin(t) if s == "fine" else 10 + t / 10,
                 lambda s, t: 0.3)
    assert len(lines) == 1 and "fine stage's PSNR has stayed at 9.2" in lines[0]
    assert "coarse stage's rose" in lines[0]


def test_batch_noise_on_a_plateau_is_not_a_stall_but_a_noisy_stall_is():
    # a 256-ray batch's PSNR scatters by about 1 dB a step (a 16 + 32 hierarchical run at
    # step 4600: fine 24.4 +- 1.1, coarse 20.8 +- 0.5); 10-step means called that a stall
    rng = np.random.default_rng(0)
    noise = {"coarse": 0.5, "fine": 1.1}

    def run(monitor, level):
        return feed(monitor, 3000, lambda s, t: level(s, t) + noise[s] * rng.standard_normal(),
                    lambda s, t: 0.5)

    flat = lambda s, t: 20.8 if s == "coarse" else 24.4  # noqa: E731
    assert run(StageMonitor(["coarse", "fine"], patience=200), flat) == []
    assert run(StageMonitor(["coarse", "fine"], patience=200, smooth=10), flat) != []
    stuck = lambda s, t: 9.2 if s == "fine" else 10 + min(t, 1000) / 100  # noqa: E731
    lines = run(StageMonitor(["coarse", "fine"], patience=200), stuck)
    assert len(lines) == 1 and "fine stage's PSNR has stayed at 9." in lines[0]


def test_no_warning_when_stages_learn_or_plateau_together():
    m = StageMonitor(["coarse", "fine"], patience=40)
    assert feed(m, 200, lambda s, t: 10 + 5 * (1 - np.exp(-t / 30)), lambda s, t: 0.4) == []
    flat = StageMonitor(["coarse", "fine"], patience=40)  # converged: nothing moves
    assert feed(flat, 200, lambda s, t: 25.0, lambda s, t: 0.2) == []
    off = StageMonitor(["coarse", "fine"], patience=0)
    assert feed(off, 100, lambda s, t: 9.0, lambda s, t: 0.0) == []


def test_a_stage_that_recovers_is_reported_again_if_it_dies_again():
    m = StageMonitor(["coarse"], patience=10)
    kept = lambda s, t: 0.0 if t <= 20 or t > 40 else 0.5  # noqa: E731
    lines = feed(m, 60, lambda s, t: 10.0, kept)
    assert [line.split(":")[0] for line in lines] == ["step 10", "step 50"]


@pytest.mark.slow
def test_a_stage_forced_dead_is_detected_in_a_real_run(tiny_embedded, tmp_path):
    logs = []
    cfg = tiny_config(tiny_embedded, tmp_path / "run", max_steps=8, image_every=0,
                      ckpt_every=0, stall_steps=5, log_every=4)
    trainer = Trainer(cfg, log=logs.append)
    # a density bias far below zero: ReLU gives sigma = 0 at every sample and no gradient
    # reaches the fine network, as after the dead first step on the embedded scene
    trainer.fine.mlp.density_head.bias.assign([-1e4])
    stats = trainer.train()
    warnings = [line for line in logs if line.startswith("warning:")]
    assert len(warnings) == 1 and "fine stage's density has been 0" in warnings[0]
    assert "step 5:" in warnings[0]
    assert stats["live_fraction_fine"] == 0 and stats["live_fraction_coarse"] > 0
    assert stats["stage_warnings"] == 1


def test_the_fine_network_follows_the_coarse_size_unless_set():
    cfg = config_from_flagfile("experiments/configs/embedded.flags", ["--n_importance=64"])
    assert cfg.model.netwidth == 128 and cfg.model.fine_width == 128
    fine = methods.get(cfg.render.method).build_field(cfg, "fine", "float32")
    assert fine.mlp.hidden[0].units == 128 and len(fine.mlp.hidden) == 8
    wide = config_from_flagfile("experiments/configs/embedded.flags",
                                ["--n_importance=64", "--netwidth_fine=256"])
    assert wide.model.fine_width == 256
