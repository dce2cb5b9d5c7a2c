"""Trainer: a Run (run.py: scene, fields, grid, checkpoints) that trains.

It adds the optimizer, the run folder's one-writer lock (runlock.py) and the loop: the
compiled step (train_step.py) and, around it, the hooks (hooks.py) for the grid refresh,
the warm-up's precision switch, progress and summaries, the stage health, held-out
images and checkpoints. The training rays come from data/batching.py.

A run's training time so far (`elapsed`: data and train steps, over every resume) is
recorded beside its checkpoints (checkpoints/elapsed.json, step -> seconds) rather than
in them, so that checkpoints of older runs restore unchanged; a time budget
(--max_seconds) is spent against it and the budget's learning-rate decay reads it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Dict, List, Optional, Tuple, Union

import tensorflow as tf

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.data import Scene, batching
from cheaper_nerf_tf.methods import optimizers
from cheaper_nerf_tf.training import checkpoints, devices, hooks, rundir, summaries, train_step
from cheaper_nerf_tf.training.run import Logger, Run
from cheaper_nerf_tf.training.runlock import RunLock
from cheaper_nerf_tf.training.setup import RunSetup


class Trainer(Run):
    """Owns a run: a Run plus its optimizer, lock and training loop."""

    def __init__(self, config: Union[Config, RunSetup], scene: Optional[Scene] = None,
                 log: Logger = print):
        super().__init__(config, scene, log)
        with self.strategy.scope():
            self.optimizer = self.method.make_optimizer(self.cfg, self.trainable_variables)
            self.optimizer.build(self.trainable_variables)
        self.checkpoints = self._checkpoint_store()  # now with the optimizer's state
        self.budget_lr = optimizers.budget_schedule(self.optimizer)
        self.elapsed = 0.0  # training seconds of the run so far (the module docstring)
        self.lock = RunLock(self.run_dir, log)
        self._train_step = None
        self._step_warm = False  # _train_step was made for the warm-up's policy
        self._fresh_done = False
        self._announced = False
        self._batcher = None
        self._writer = None
        self.step_times: List[float] = []
        self.xla_shapes: set = set()  # cheaper_hash: the padded sizes compiled so far
        self.health = summaries.StepHealth(
            [s for s in ("coarse", "fine") if s == "coarse" or self.fine is not None],
            patience=self.cfg.train.stall_steps, max_bad=self.cfg.train.max_bad_steps,
            use_mask=self.cfg.render.density_mask, has_grid=self.grid is not None, log=log)

    def _legacy_objects(self):
        objects = super()._legacy_objects()
        if hasattr(self, "optimizer"):  # built after the Run's first checkpoint store
            objects["optimizer"] = self.optimizer
        return objects

    def _legacy_checkpoint(self) -> tf.train.Checkpoint:
        return tf.train.Checkpoint(**self._legacy_objects())

    # --- state ---------------------------------------------------------------------------
    def restore(self) -> int:
        step = super().restore()
        if step:
            self.sampler.restored()
        self.elapsed = self._recorded_elapsed(step)
        return step

    def save(self) -> Optional[str]:
        if not all(bool(tf.reduce_all(tf.math.is_finite(v))) for v in self.trainable_variables):
            self.log("not saving a checkpoint: the weights hold NaN/Inf")
            return None
        step = self.step_value
        self._record_elapsed(step)  # first: a checkpoint never lacks its time
        return self.checkpoints.save(step)

    @property
    def _elapsed_path(self) -> str:
        return os.path.join(self.checkpoints.directory, "elapsed.json")

    def _read_elapsed(self) -> Dict[str, float]:
        try:
            with open(self._elapsed_path) as f:
                return {str(k): float(v) for k, v in json.load(f).items()}
        except (OSError, ValueError, AttributeError):
            return {}

    def _record_elapsed(self, step: int) -> None:
        """elapsed for step, beside the checkpoint about to be written (atomic); entries of
        checkpoints no longer kept are dropped."""
        kept = {str(checkpoints.step_of(p)) for p in self.checkpoints.recorded()}
        record = {k: v for k, v in self._read_elapsed().items() if k in kept}
        record[str(step)] = self.elapsed
        os.makedirs(self.checkpoints.directory, exist_ok=True)
        tmp = self._elapsed_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(record, f, indent=1, sort_keys=True)
        os.replace(tmp, self._elapsed_path)

    def _recorded_elapsed(self, step: int) -> float:
        """The training seconds recorded for step (0 for a fresh run); a run saved before
        the record existed counts from the restore, and says so where it has a budget."""
        if not step:
            return 0.0
        record = self._read_elapsed()
        if str(step) in record:
            return record[str(step)]
        if self.cfg.train.max_seconds > 0:
            self.log(f"no training time is recorded for step {step} (a run saved before "
                     "checkpoints/elapsed.json): its time budget counts from now")
        return 0.0

    def write_config(self) -> None:
        """The resolved config (plus device and scene) as <run_dir>/config.json."""
        resolved = self.cfg.to_dict()
        resolved["device"] = devices.describe()
        if self.precision_choice:
            resolved["precision_choice"] = self.precision_choice
        resolved["scene_summary"] = self.scene.summary()
        rundir.write_config(self.run_dir, resolved)

    def start_fresh(self) -> None:
        """--fresh: move the run's checkpoints aside (never deleted) and start at step 0."""
        moved = self.checkpoints.move_aside()
        if moved:
            self.log(f"--fresh: moved the old checkpoints to {moved}; training from step 0")

    def make_train_step(self) -> Callable:
        return train_step.make_train_step(self.cfg, self.method, self.coarse, self.fine,
                                          self.optimizer, self.step, self.context,
                                          self.strategy)

    @property
    def grid_points(self) -> int:
        """Density evaluations spent on the sampler's refreshes in this process."""
        return self.sampler.queried_points

    # --- training ------------------------------------------------------------------------
    def train(self, until: Optional[int] = None,
              max_seconds: Optional[float] = None) -> Dict[str, float]:
        """Train until step `until` (default cfg.train.max_steps), or until this call has
        spent max_seconds of training time (the step that crosses it is finished), resuming
        from the newest readable checkpoint; the chief holds the run directory's lock.

        Returns the last logged statistics plus steps_run, train_seconds (time in data and
        train steps only: no logging, images or checkpoints), seconds (wall time),
        mean_mlp_points and mean_composited_fraction (over every step of this call: the
        logged window's means cover its last window only, whose length depends on the
        time), bad_steps, all_masked_steps and stage_warnings. Per-step times are
        appended to self.step_times.
        """
        if not self.is_chief:
            return self._train(until, max_seconds)
        with self.lock:
            return self._train(until, max_seconds)

    def _hooks(self, writer) -> Tuple[List[hooks.Hook], hooks.Progress, hooks.Checkpoints]:
        """The loop's hooks, in the order they run after a step (the method's first), and
        of them the progress and the checkpoint hooks, which the loop also asks."""
        t = self.cfg.train
        progress = hooks.Progress(writer, t.log_every, self._log_window)
        saver = hooks.Checkpoints(t.ckpt_every, self.save, lambda: self.step_value)
        out = self.method.hooks(self) + [
            hooks.StageHealth(self.health), progress,
            hooks.HeldoutImages(writer, t.image_every, self.render_image, self.scene,
                                self.scene.downscaled(self.view_factor()),
                                self.depth_image, lambda: self.rays_per_second),
            saver]
        return out, progress, saver

    def retrace(self) -> None:
        """Make the compiled step anew (in the policy the MLPs are in now)."""
        self._train_step, self._step_warm = self.make_train_step(), self.policy.warm

    def _train(self, until: Optional[int], max_seconds: Optional[float]) -> Dict[str, float]:
        call = self._begin(until, max_seconds)
        if call is None:
            return {"steps_run": 0, "seconds": 0.0, "train_seconds": 0.0}
        if self._writer is None:
            self._writer = (tf.summary.create_file_writer(self.run_dir) if self.is_chief
                            else tf.summary.create_noop_writer())
        first_time = len(self.step_times)
        t_begin = time.perf_counter()
        progress = self._run_steps(call, self._writer)
        self._writer.flush()
        stats = dict(progress.stats)
        counted = len(self.step_times) - first_time
        if counted:
            stats.update(mean_mlp_points=call.points_sum / counted,
                         mean_composited_fraction=call.fraction_sum / counted)
        stats.update(steps_run=self.step_value - call.start, train_seconds=call.train_seconds,
                     seconds=time.perf_counter() - t_begin, grid_points=self.grid_points,
                     **self.health.counters())
        return stats

    def _begin(self, until: Optional[int], max_seconds: Optional[float]) -> Optional["_Call"]:
        """A call's start: --fresh, the restore, the sampler's catch-up (training time),
        the config written, the budget's share; None (said why) where nothing is left to
        train."""
        t = self.cfg.train
        end = t.max_steps if until is None else min(until, t.max_steps)
        if t.fresh and not self._fresh_done:
            self.start_fresh()
        self._fresh_done = True
        start = self.restore() if self.step_value == 0 else self.step_value
        budget = t.max_seconds
        if budget > 0 and budget - self.elapsed <= 0:
            self.log(f"the time budget of {budget:.0f} s is spent ({self.elapsed:.0f} s of "
                     f"training by step {start}): nothing to train (a larger --budget or "
                     "--max_seconds trains on)")
            return None
        t_grid = time.perf_counter()
        # a run stopped between its step and that step's refresh: the refresh counts as
        # training time
        self.sampler.catch_up(start, self.grid_density)
        caught_up = time.perf_counter() - t_grid
        spent_before = self.elapsed  # this call's budget counts from here (catch-up included)
        self.elapsed += caught_up
        self.write_config()
        if start >= end:
            self.log(f"already at step {start} >= {end}: nothing to train")
            return None
        if budget > 0:
            left = budget - spent_before
            max_seconds = left if max_seconds is None else min(max_seconds, left)
            self.log(f"time budget {budget:.0f} s of training: {self.elapsed:.0f} s used, "
                     f"{budget - self.elapsed:.0f} s left (then a checkpoint)")
        if not self._announced:
            self._announced = True
            self.log(f"{self.scene.summary()}; method {self.cfg.render.method}; "
                     f"{devices.describe()}")
        return _Call(start, end, max_seconds, caught_up)

    def _run_steps(self, call: "_Call", writer) -> hooks.Progress:
        """The loop of one call: a step, its in-step hooks (training time), then, after a
        finite step, the others; a checkpoint on Ctrl-C. Returns the progress hook."""
        budget = self.cfg.train.max_seconds
        dataset = batching.train_dataset(self._batcher_for, self.strategy,
                                         self.cfg.train.batch_size, call.start, call.end)
        # under auto, cheaper_occ's unpruned warm-up steps may run in bfloat16 (precision.py)
        warm = self.policy.warm_policy is not None and call.start < self.cfg.render.occ_warmup
        loop_hooks, progress, saver = self._hooks(writer)
        in_step = [h for h in loop_hooks if h.in_step]
        after = [h for h in loop_hooks if not h.in_step]
        info: Optional[hooks.StepInfo] = None
        bad_run = 0
        batches = iter(dataset)
        with checkpoints.SaveOnInterrupt(self.save, lambda: self.step_value,
                                         self.log), self.policy.using(warm):
            if self._train_step is None or self._step_warm != self.policy.warm:
                self.retrace()
            while True:
                t0 = time.perf_counter()
                try:
                    batch = next(batches)
                except StopIteration:
                    break
                if self.budget_lr is not None:  # the decay follows the budget's time
                    self.budget_lr.fraction.assign(self.elapsed / budget)
                stats = self._train_step(batch).to_floats()
                info = hooks.StepInfo(self.step_value, stats, call.end,
                                      finite=stats.finite >= 1)
                call.points_sum += stats.mlp_points
                call.fraction_sum += stats.composited_fraction
                for h in in_step:  # part of the step's cost
                    h.after_step(info)
                dt = time.perf_counter() - t0
                call.train_seconds += dt
                self.elapsed += dt
                self.step_times.append(dt)
                progress.count()
                if not info.finite:
                    bad_run = self.health.bad_step(writer, info.step, bad_run + 1,
                                                   self.run_dir)
                    continue
                bad_run = 0
                info.time_up = call.time_up()
                info.seconds_left = call.seconds_left()
                for h in after:
                    h.after_step(info)
                if info.time_up:
                    break
            saver.last_finite = bad_run == 0
            for h in loop_hooks:
                h.end(info)
        return progress

    def _batcher_for(self, batch_size: int) -> batching.RayBatcher:
        """The training-ray batcher of batch_size rays (cached: it holds the images)."""
        if self._batcher is None or self._batcher.batch_size != batch_size:
            self._batcher = batching.scene_batcher(self.scene, self.cfg.train, batch_size)
        return self._batcher

    def _log_window(self, writer, step, window: List[hooks.StepStats], t_start, n_steps,
                    seconds_left: Optional[float] = None) -> Dict[str, float]:
        """The window's progress line and train/ scalars; returns the window's means by
        their TensorBoard names, with seconds_per_step and lr."""
        t = self.cfg.train
        sec_per_step = max(time.perf_counter() - t_start, 1e-9) / max(n_steps, 1)
        mean = hooks.StepStats.mean(window) if window else None
        scalars = mean.scalars() if mean else {}
        lr = float(self.optimizer.learning_rate)
        summaries.write_scalars(writer, step, scalars, {
            "lr": lr, "seconds_per_step": sec_per_step,
            "rays_per_second": t.batch_size / sec_per_step, **self.health.counters()})
        if mean:
            self.log(summaries.progress_line(step, t.max_steps, mean, sec_per_step,
                                             self.cfg.render.density_mask, self.grid is not None,
                                             seconds_left))
        scalars.update(seconds_per_step=sec_per_step, lr=lr)
        self.rays_per_second = t.batch_size / sec_per_step
        return scalars


@dataclasses.dataclass
class _Call:
    """One train() call's steps: from start to end, within max_seconds of training
    (None: no limit); train_seconds so far (the catch-up's, then each step's), and the
    sums of its steps' MLP points and composited fractions."""

    start: int
    end: int
    max_seconds: Optional[float]
    train_seconds: float
    points_sum: float = 0.0
    fraction_sum: float = 0.0

    def time_up(self) -> bool:
        return self.max_seconds is not None and self.train_seconds >= self.max_seconds

    def seconds_left(self) -> Optional[float]:
        return (None if self.max_seconds is None
                else max(self.max_seconds - self.train_seconds, 0))
