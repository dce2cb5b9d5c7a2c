"""Long runs on a shared machine: damaged checkpoints, two writers, full or unwritable
disks, settings a checkpoint cannot hold. Each test injects its fault."""

import errno
import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.errors import CheckpointError, ConfigError, RunDirError, RunLocked
from cheaper_nerf_tf.training import checkpoints
from cheaper_nerf_tf.training.runlock import RunLock
from cheaper_nerf_tf.training.trainer import Trainer
from conftest import ROOT, tiny_config


def quiet_trainer(data_dir, run, logs=None, **train):
    cfg = tiny_config(data_dir, run, **{"image_every": 0, **train})
    return Trainer(cfg, log=(logs.append if logs is not None else lambda s: None))


def cut_short(prefix: str) -> None:
    """Truncate a checkpoint's data file to half: what a full disk or a crash leaves."""
    data = glob.glob(prefix + ".data-*")[0]
    with open(data, "r+b") as f:
        f.truncate(os.path.getsize(data) // 2)


def weights(trainer):
    return [v.numpy().copy() for v in trainer.trainable_variables]


@pytest.mark.slow
def test_a_damaged_latest_checkpoint_falls_back_to_the_newest_readable_one(
        tiny_embedded, tmp_path):
    run = tmp_path / "run"
    first = quiet_trainer(tiny_embedded, run, max_steps=3, ckpt_every=1, keep_checkpoints=3)
    first.train()
    ckdir = str(run / "checkpoints")
    assert [checkpoints.step_of(p) for p in first.checkpoints.recorded()] == [3, 2, 1]
    # the weights at step 2, to compare with the fallback's
    ref = Trainer(first.cfg, log=lambda s: None)
    ref.checkpoints.checkpoint.restore(os.path.join(ckdir, "ckpt-2"))
    cut_short(os.path.join(ckdir, "ckpt-3"))

    logs = []
    again = quiet_trainer(tiny_embedded, run, logs, max_steps=4, ckpt_every=1)
    assert again.restore() == 2
    notice = [line for line in logs if "cannot be read" in line]
    assert len(notice) == 1 and "ckpt-3" in notice[0] and "using the older ckpt-2" in notice[0]
    assert "\n" not in notice[0]
    for a, b in zip(weights(ref), weights(again)):
        np.testing.assert_array_equal(a, b)
    assert again.train()["steps_run"] == 2  # steps 3 and 4, ckpt-3 written anew
    for path in again.checkpoints.recorded():
        checkpoints.read_back(path)  # every recorded checkpoint reads whole now


def test_a_garbled_state_file_does_not_hide_good_checkpoints(tmp_path):
    v = tf.Variable([1.0, 2.0])
    logs = []
    store = checkpoints.CheckpointStore(tf.train.Checkpoint(v=v), str(tmp_path), 3, logs.append)
    store.save(5)
    with open(tmp_path / "checkpoint", "wb") as f:
        f.write(b"model_checkpoint_path: \"ckpt-5\nall_mod\xff")  # cut mid-write
    v.assign([0.0, 0.0])
    assert store.restore().endswith("ckpt-5")
    np.testing.assert_array_equal(v.numpy(), [1.0, 2.0])
    assert any("state file" in line for line in logs)


def test_no_readable_checkpoint_is_one_line_and_nothing_is_deleted(tmp_path):
    v = tf.Variable([1.0])
    store = checkpoints.CheckpointStore(tf.train.Checkpoint(v=v), str(tmp_path), 3,
                                        lambda s: None)
    store.save(1)
    store.save(2)
    for p in store.recorded():
        cut_short(p)
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(CheckpointError) as e:
        store.restore()
    msg = str(e.value)
    assert "\n" not in msg and "--fresh" in msg and "ckpt-2" in msg and "ckpt-1" in msg
    assert sorted(os.listdir(tmp_path)) == before


def test_a_failed_save_leaves_the_previous_checkpoint_the_latest(tmp_path, monkeypatch):
    v = tf.Variable([1.0, 2.0, 3.0])
    ckpt = tf.train.Checkpoint(v=v)
    store = checkpoints.CheckpointStore(ckpt, str(tmp_path), 3, lambda s: None)
    good = store.save(1)
    v.assign([7.0, 8.0, 9.0])

    def full_disk(self, prefix, options=None):
        with open(prefix + ".index", "wb") as f:
            f.write(b"\0" * 10)  # a partial file, as a full disk leaves it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(tf.train.Checkpoint, "write", full_disk)
    with pytest.raises(RunDirError, match="No space left on device") as e:
        store.save(2)
    assert "\n" not in str(e.value) and "ckpt-1 is kept" in str(e.value)
    monkeypatch.undo()

    real_write = tf.train.Checkpoint.write

    def lying_disk(self, prefix, options=None):  # reports success, keeps half the data
        path = real_write(self, prefix, options=options)
        cut_short(path)
        return path

    monkeypatch.setattr(tf.train.Checkpoint, "write", lying_disk)
    with pytest.raises(RunDirError, match="did not read back"):
        store.save(3)
    monkeypatch.undo()
    assert store.latest == good
    assert sorted(os.listdir(tmp_path)) == ["checkpoint", "ckpt-1.data-00000-of-00001",
                                            "ckpt-1.index"]  # no temporary files left
    v.assign([0.0, 0.0, 0.0])
    assert store.restore() == good
    np.testing.assert_array_equal(v.numpy(), [1.0, 2.0, 3.0])


def test_pruning_keeps_the_newest_verified_checkpoints(tmp_path):
    v = tf.Variable(0.0)
    store = checkpoints.CheckpointStore(tf.train.Checkpoint(v=v), str(tmp_path), 2,
                                        lambda s: None)
    for step in range(1, 6):
        v.assign(float(step))
        store.save(step)
    assert [checkpoints.step_of(p) for p in store.recorded()] == [5, 4]
    assert sorted(glob.glob(str(tmp_path / "ckpt-*.index"))) == [
        str(tmp_path / "ckpt-4.index"), str(tmp_path / "ckpt-5.index")]
    state = tf.train.get_checkpoint_state(str(tmp_path))  # TF's own reader agrees
    assert os.path.basename(state.model_checkpoint_path) == "ckpt-5"


@pytest.mark.slow
def test_a_full_disk_during_training_stops_with_one_line_and_resumes(
        tiny_embedded, tmp_path, monkeypatch):
    run = tmp_path / "run"
    trainer = quiet_trainer(tiny_embedded, run, max_steps=4, ckpt_every=2)
    real_write = tf.train.Checkpoint.write

    def write(self, prefix, options=None):
        if "ckpt-4" in prefix:
            raise tf.errors.ResourceExhaustedError(None, None, "No space left on device")
        return real_write(self, prefix, options=options)

    monkeypatch.setattr(tf.train.Checkpoint, "write", write)
    with pytest.raises(RunDirError, match="cannot write checkpoint .*ckpt-4"):
        trainer.train()
    monkeypatch.undo()
    again = quiet_trainer(tiny_embedded, run, max_steps=4, ckpt_every=2)
    assert again.restore() == 2
    assert again.train()["steps_run"] == 2


def test_an_unwritable_run_directory_is_one_line(tiny_embedded, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    trainer = quiet_trainer(tiny_embedded, blocker / "run", max_steps=1)
    with pytest.raises(RunDirError, match="cannot write to the run directory") as e:
        trainer.train()
    assert "\n" not in str(e.value) and "--run_dir" in str(e.value)


@pytest.mark.slow
def test_resuming_with_settings_the_checkpoint_cannot_hold_names_them(tiny_embedded, tmp_path):
    run = tmp_path / "run"
    quiet_trainer(tiny_embedded, run, max_steps=1).train()
    wider = tiny_config(tiny_embedded, run, max_steps=2, image_every=0)
    wider = wider.replace(model={"netwidth": 32, "netwidth_fine": 0})
    with pytest.raises(ConfigError) as e:
        Trainer(wider, log=lambda s: None).train()
    msg = str(e.value)
    assert "--netwidth=16 (now 32)" in msg and "--run_dir" in msg and "\n" not in msg
    # the run is untouched: the original settings resume it
    assert quiet_trainer(tiny_embedded, run, max_steps=2).train()["steps_run"] == 1


def test_settings_mismatch_resolves_fine_sizes_that_follow_the_coarse_ones():
    saved = {"model": {"netwidth": 128, "netwidth_fine": 0, "netdepth": 8, "netdepth_fine": 0},
             "render": {"n_importance": 64, "method": "vanilla"}, "train": {}}
    same = {"model": {"netwidth": 128, "netwidth_fine": 128, "netdepth": 8, "netdepth_fine": 8},
            "render": {"n_importance": 32, "method": "vanilla"}, "train": {}}
    assert checkpoints.settings_mismatch(saved, same) == []
    other = json.loads(json.dumps(same))
    other["model"]["netwidth_fine"] = 256
    assert checkpoints.settings_mismatch(saved, other) == ["--netwidth_fine=128 (now 256)"]


# --- one writer per run directory --------------------------------------------------------

HOLD = ("import sys, time; sys.path.insert(0, {root!r}); "
        "from cheaper_nerf_tf.training.runlock import RunLock; RunLock({run!r}).acquire(); "
        "print('held', flush=True); time.sleep(60)")


def hold_lock(run_dir):
    proc = subprocess.Popen([sys.executable, "-c", HOLD.format(root=ROOT, run=str(run_dir))],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_naming_the_first(tmp_path):
    proc = hold_lock(tmp_path / "run")
    try:
        with pytest.raises(RunLocked) as e:
            RunLock(str(tmp_path / "run")).acquire()
        msg = str(e.value)
        assert f"pid {proc.pid}" in msg and "--run_dir" in msg and "\n" not in msg
    finally:
        proc.kill()
        proc.wait()


def test_a_lock_left_by_a_killed_process_is_taken_over_with_a_message(tmp_path):
    proc = hold_lock(tmp_path / "run")
    os.kill(proc.pid, signal.SIGKILL)  # no chance to clean up
    proc.wait()
    logs = []
    with RunLock(str(tmp_path / "run"), logs.append) as lock:
        assert lock.held
        assert len(logs) == 1 and f"pid {proc.pid}" in logs[0] and "taking over" in logs[0]
        with open(tmp_path / "run" / "train.lock") as f:
            assert json.load(f)["pid"] == os.getpid()
        with pytest.raises(RunLocked):  # held now: a second lock in this process fails too
            RunLock(str(tmp_path / "run")).acquire()
    with RunLock(str(tmp_path / "run"), logs.append):  # released cleanly: no notice
        assert len(logs) == 1


@pytest.mark.slow
@pytest.mark.heavy  # over 20 s on one core of the slowest CPU kind met (AVX2-only EPYC)
def test_a_second_trainer_exits_2_and_evaluation_needs_no_lock(tiny_embedded, tmp_path):
    run = tmp_path / "run"
    quiet_trainer(tiny_embedded, run, max_steps=1).train()
    proc = hold_lock(run)
    try:
        cmd = [sys.executable, "-m", "cheaper_nerf_tf.cli.train",
               "--flagfile=experiments/configs/embedded.flags", f"--data_dir={tiny_embedded}",
               "--procedural_size=16", "--netwidth=16", "--netdepth=2", "--skips=",
               "--multires=4", "--multires_views=2", "--n_samples=16", "--n_importance=8",
               "--batch_size=64", "--max_steps=2", f"--run_dir={run}", "--image_every=0"]
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert out.returncode == 2, out.stderr[-2000:]
        err = [line for line in out.stderr.splitlines() if line.startswith("error:")]
        assert len(err) == 1 and f"pid {proc.pid}" in err[0]
        assert "Traceback" not in out.stderr
        # reading the run while it is locked: evaluation takes no lock
        reader = quiet_trainer(tiny_embedded, run, max_steps=1)
        assert reader.restore() == 1
        assert reader.evaluate("test", with_lpips=False, write=False)["num_images"] == 2
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.slow
def test_fresh_moves_damaged_checkpoints_aside_and_starts_over(tiny_embedded, tmp_path):
    run = tmp_path / "run"
    first = quiet_trainer(tiny_embedded, run, max_steps=2, ckpt_every=1)
    first.train()
    for p in first.checkpoints.recorded():
        cut_short(p)
    with pytest.raises(CheckpointError, match="--fresh"):
        quiet_trainer(tiny_embedded, run, max_steps=3).train()
    logs = []
    fresh = quiet_trainer(tiny_embedded, run, logs, max_steps=1, fresh=True)
    assert fresh.train()["steps_run"] == 1
    moved = glob.glob(str(run / "checkpoints.replaced-*"))
    assert len(moved) == 1 and glob.glob(os.path.join(moved[0], "ckpt-2.*"))
    assert any("--fresh: moved" in line for line in logs)
    assert checkpoints.step_of(fresh.checkpoints.latest) == 1


def test_interrupt_saves_under_the_lock_and_releases_it(tiny_embedded, tmp_path):
    """Ctrl-C mid-run: a checkpoint is written and the lock is free for the next run."""
    run = tmp_path / "run"
    trainer = quiet_trainer(tiny_embedded, run, max_steps=50, ckpt_every=0)
    original = trainer.health.watch
    calls = []

    def interrupt_at_3(step, out):
        calls.append(step)
        if step == 3:
            raise KeyboardInterrupt
        return original(step, out)

    trainer.health.watch = interrupt_at_3
    t0 = time.time()
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    assert time.time() - t0 < 300
    assert checkpoints.step_of(trainer.checkpoints.latest) == 3
    with RunLock(str(run)) as lock:
        assert lock.held


def test_tensorboard_serves_localhost_unless_host_is_given():
    def command(*args, env=None):
        out = subprocess.run(["make", "-s", "-n", "tensorboard", *args], capture_output=True,
                             text=True, cwd=ROOT, env=env, timeout=60)
        return [line for line in out.stdout.splitlines() if "tensorboard --logdir" in line][0]

    assert "--host localhost" in command() and "--bind_all" not in command()
    assert "--host 0.0.0.0" in command("HOST=0.0.0.0")
    # an exported HOST (zsh and tcsh set it to the machine's name) does not widen it
    assert "--host localhost" in command(env={**os.environ, "HOST": "example-host"})


def test_sigterm_outside_training_is_an_interrupt_with_a_message():
    # an entry point's work outside the training loop's own handler (make eval, the final
    # views): a stop there used to be a silent exit 143
    proc = subprocess.Popen(
        [sys.executable, "-c", "import time, sys; from cheaper_nerf_tf.cli import run_main; "
         "run_main(lambda argv: (print('ready', flush=True), time.sleep(60)))"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
