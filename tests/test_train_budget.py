"""A run that knows its time budget (--max_seconds, make train BUDGET=15m): it stops on
time with a checkpoint, the same command resumes with what is left, and the learning
rate decays by the elapsed fraction of the budget."""
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, tiny_config


@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0, 1.7])
def test_the_budget_decay_follows_the_elapsed_fraction(fraction):
    from cheaper_nerf_tf.methods.optimizers import BudgetDecay

    schedule = BudgetDecay(1e-2)
    schedule.fraction.assign(fraction)
    want = 1e-2 * 0.1 ** (min(fraction, 1.0) / 2.5)  # 0.4x at the end, then held
    np.testing.assert_allclose(float(schedule(12345)), want, rtol=1e-6)


def test_the_budget_decay_ends_where_it_is_told_and_only_under_a_budget(tmp_path):
    from cheaper_nerf_tf import methods
    from cheaper_nerf_tf.errors import ConfigError
    from cheaper_nerf_tf.methods.optimizers import BudgetDecay, lr_schedule

    schedule = BudgetDecay(1e-2, end=0.05)
    schedule.fraction.assign(0.5)
    np.testing.assert_allclose(float(schedule(0)), 1e-2 * 0.05 ** 0.5, rtol=1e-6)
    cfg = tiny_config(str(tmp_path), str(tmp_path / "run"), max_seconds=10.0,
                      lrate_budget_end=0.1)
    assert lr_schedule(1e-2, cfg).end == pytest.approx(0.1)
    with pytest.raises(ConfigError, match="--lrate_budget_end=0.1 shapes the decay"):
        methods.resolve(tiny_config(str(tmp_path), str(tmp_path / "run"),
                                    lrate_budget_end=0.1))


def test_a_budget_is_refused_beside_a_step_decay(tmp_path):
    from cheaper_nerf_tf import methods
    from cheaper_nerf_tf.errors import ConfigError

    cfg = tiny_config(str(tmp_path), str(tmp_path / "run"), max_seconds=10.0,
                      lrate_decay_steps=500)
    with pytest.raises(ConfigError, match="--lrate_decay_steps=500 counts steps"):
        methods.resolve(cfg)


def budget_trainer(data_dir, run_dir, seconds, log):
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg = tiny_config(data_dir, run_dir, method="cheaper", max_seconds=seconds,
                      max_steps=10 ** 9, ckpt_every=10 ** 6, log_every=10 ** 6, image_every=0)
    return Trainer(cfg, log=log)


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_a_budget_run_stops_on_time_checkpointed_and_resumes_with_what_is_left(
        tiny_embedded, tmp_path):
    lines = []
    run_dir = str(tmp_path / "run")
    first = budget_trainer(tiny_embedded, run_dir, 3.0, lines.append)
    stats = first.train()
    assert stats["steps_run"] > 0
    # stopped by the first step that crossed the budget, not before, not later
    assert first.elapsed >= 3.0 > first.elapsed - max(first.step_times)
    step = first.step_value
    assert os.path.exists(os.path.join(run_dir, "checkpoints", f"ckpt-{step}.index"))
    record = json.loads(open(os.path.join(run_dir, "checkpoints", "elapsed.json")).read())
    assert record == {str(step): pytest.approx(first.elapsed)}
    # the schedule was last set before the last step: the time spent then, of the budget
    np.testing.assert_allclose(float(first.budget_lr.fraction),
                               (first.elapsed - first.step_times[-1]) / 3.0, rtol=1e-4,
                               atol=1e-6)
    assert any("3 s left" in line for line in lines)

    lines.clear()  # the same command again: the budget is spent
    again = budget_trainer(tiny_embedded, run_dir, 3.0, lines.append)
    assert again.train()["steps_run"] == 0 and again.step_value == step
    assert any("time budget of 3 s is spent" in line for line in lines)

    lines.clear()  # a larger budget trains what is left, from the recorded time
    # (2 s past what the first run used: on a loaded machine its first step, the
    # tracing, can outlast a fixed larger budget)
    larger = float(np.ceil(first.elapsed)) + 2.0
    more = budget_trainer(tiny_embedded, run_dir, larger, lines.append)
    assert more.train()["steps_run"] > 0 and more.step_value > step
    assert any(f"{first.elapsed:.0f} s used" in line for line in lines)
    assert more.elapsed >= larger > more.elapsed - max(more.step_times)
    assert float(more.budget_lr.fraction) >= first.elapsed / larger  # counted from the record


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_make_train_budget_is_the_entry_points_budget(tmp_path):
    cmd = [sys.executable, "-m", "cheaper_nerf_tf.cli.train",
           "--flagfile=experiments/configs/embedded.flags", "--method=cheaper",
           f"--data_dir={tmp_path / 'scene'}", "--procedural_size=16", "--netwidth=16",
           "--netdepth=2", "--batch_size=64", "--log_every=1", "--image_every=0",
           f"--run_dir={tmp_path / 'run'}", "--budget=4s"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = done.stdout + done.stderr
    assert "time budget 4 s of training: 0 s used, 4 s left" in out
    # 4 s, or more where the step that crossed the budget (the first: the tracing) was slow
    used = re.search(r"time budget: (\d+) s of 4 s of training used", out)
    assert used and int(used.group(1)) >= 4, out[-2000:]
    assert "/1000000000" not in out  # progress shows the time left, not a step count
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["train"]["max_seconds"] == 4.0
    bad = subprocess.run(cmd[:-1] + ["--budget=soon"], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert bad.returncode != 0 and "--budget='soon' is not a time" in bad.stderr
    assert "Traceback" not in bad.stderr


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_a_run_without_a_time_record_takes_a_budget_and_back(tiny_embedded, tmp_path):
    """Checkpoints hold no budget state: a step-run's checkpoint restores under a budget
    (its time counted from then, said once) and a budget run's under a step count."""
    from cheaper_nerf_tf.training.trainer import Trainer

    run_dir = str(tmp_path / "run")
    steps = Trainer(tiny_config(tiny_embedded, run_dir, method="cheaper", max_steps=2,
                                image_every=0), log=lambda s: None)
    steps.train()
    os.remove(os.path.join(run_dir, "checkpoints", "elapsed.json"))  # as before the record
    lines = []
    budget = budget_trainer(tiny_embedded, run_dir, 2.0, lines.append)
    assert budget.train()["steps_run"] > 0 and budget.step_value > 2
    assert any("no training time is recorded for step 2" in line for line in lines)
    back = Trainer(tiny_config(tiny_embedded, run_dir, method="cheaper",
                               max_steps=budget.step_value + 2, image_every=0),
                   log=lambda s: None)
    assert back.train()["steps_run"] == 2
