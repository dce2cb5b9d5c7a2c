"""Trainer: owns a run (scene, fields, optimizer, grid, run directory) and its loop.

The Trainer composes the run's parts: compiled functions (train_step.py), checkpoints
(checkpoints.py), the one-writer lock (runlock.py), progress and the health of its steps
and stages (summaries.py), whole-image rendering, scoring and the held-out image
(views.py), the training rays (rays.py), the fields, grid and optimizer (builders.py) and
the --precision=auto choice (precision.py).
"""

from __future__ import annotations

import os
import time
from typing import Callable, Dict, List, Optional, Sequence

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf import (
    checkpoints,
    devices,
    occupancy,
    precision,
    rays,
    rundir,
    summaries,
    train_step,
    views,
)
from cheaper_nerf_tf.builders import build_field, build_grid, make_optimizer, scene_box
from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.datasets import Scene, load_scene
from cheaper_nerf_tf.errors import CheckpointError, ConfigError
from cheaper_nerf_tf.model import NeRFField
from cheaper_nerf_tf.runlock import RunLock

Logger = Callable[[str], None]


def default_run_dir(cfg: Config) -> str:
    return rundir.default_run_dir(cfg.data.scene, cfg.render.method)


class Trainer:
    """Owns a run: scene, fields, optimizer, grid, checkpoints and the run directory."""

    def __init__(self, config: Config, scene: Optional[Scene] = None,
                 log: Logger = print):
        self.cfg = config.validate()
        self.log = log
        self.precision_choice = ""
        warm_policy = None  # the MLPs' policy until the grid's first refresh, if another
        if self.cfg.train.precision == "auto":
            policy, why = precision.resolve(self.cfg)
            warm_policy = precision.warmup_policy(self.cfg, policy)
            self.cfg = self.cfg.replace(train={"precision": policy})
            self.precision_choice = f"--precision=auto: {policy} ({why})"
            if warm_policy:
                self.precision_choice += (f"; its {self.cfg.render.occ_warmup} warm-up steps "
                                          f"(nothing pruned yet) in {warm_policy}")
            log(self.precision_choice)
        self.run_dir = self.cfg.train.run_dir or default_run_dir(self.cfg)
        self.scene = scene if scene is not None else load_scene(self.cfg.data)
        self.strategy = devices.make_strategy(self.cfg.train.strategy)
        self.is_chief = devices.is_chief(self.strategy)
        self.background = tf.constant(self.scene.background, tf.float32)
        self.near, self.far = float(self.scene.near), float(self.scene.far)
        r = self.cfg.render
        self.aabb = scene_box(self.cfg, self.scene)
        if (r.use_grid or r.clips_rays) and self.aabb is None:
            why = f"--method={r.method}" if r.use_grid else f"--ray_clip={r.ray_clip}"
            raise ConfigError(f"{why} needs the scene's bounding box and {self.scene.name} has "
                              "none: pass --aabb=xmin,ymin,zmin,xmax,ymax,zmax")
        # one seed fixes the weight initialisation too (ray batches and samples are
        # stateless functions of the seed and the step)
        keras.utils.set_random_seed(self.cfg.train.seed)
        with self.strategy.scope():
            policy = self.cfg.train.precision
            self.coarse = build_field(self.cfg, "coarse", policy)
            self.fine = (build_field(self.cfg, "fine", policy)
                         if self.cfg.render.n_importance > 0 else None)
            self.optimizer = make_optimizer(self.cfg)
            self.optimizer.build(self.trainable_variables)
            self.step = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
            self.grid = (build_grid(self.cfg, self.scene, self.aabb)
                         if self.cfg.render.use_grid else None)
        objects = {"step": self.step, "coarse": self.coarse, "optimizer": self.optimizer}
        if self.fine is not None:
            objects["fine"] = self.fine
        if self.grid is not None:
            objects["grid"] = self.grid
        ckpt_dir = os.path.join(self.run_dir, "checkpoints")
        if not self.is_chief:  # workers write to a throwaway folder (TF's convention)
            ckpt_dir = os.path.join(self.run_dir, f"worker_tmp_{devices.task_id()}")
        self.checkpoints = checkpoints.CheckpointStore(
            tf.train.Checkpoint(**objects), ckpt_dir, self.cfg.train.keep_checkpoints, log)
        self.lock = RunLock(self.run_dir, log)
        self._train_step = None
        self._step_warm = False  # _train_step was made for the warm-up's policy
        self.policy = precision.PolicySwitch(self.fields, warm_policy,
                                             self.cfg.train.precision)
        self._render_fn = None
        r = self.cfg.render
        self.grid_schedule = (None if self.grid is None else occupancy.GridSchedule(
            self.grid, self.grid_density, warmup=r.occ_warmup, every=r.occ_update_every,
            fraction=r.occ_update_fraction, seed=self.cfg.train.seed))
        self._fresh_done = False
        self._announced = False
        self._batcher = None
        self._writer = None
        self.step_times: List[float] = []
        self.health = summaries.StepHealth(
            [s for s in ("coarse", "fine") if s == "coarse" or self.fine is not None],
            patience=self.cfg.train.stall_steps, max_bad=self.cfg.train.max_bad_steps,
            use_mask=self.cfg.render.use_mask, has_grid=self.grid is not None, log=log)

    # --- state ---------------------------------------------------------------------------
    @property
    def fields(self) -> List[NeRFField]:
        return [f for f in (self.coarse, self.fine) if f is not None]

    @property
    def step_value(self) -> int:
        """The global step as a Python int (also for a MirroredVariable)."""
        return int(self.step.numpy())

    @property
    def trainable_variables(self):
        return [v for f in self.fields for v in f.trainable_variables]

    def restore(self) -> int:
        """Restore the newest readable checkpoint if there is one; returns the step."""
        if self.checkpoints.recorded():
            rundir.check_settings(self.run_dir, self.cfg.to_dict(), self.log)
        try:
            path = self.checkpoints.restore()
        except (ValueError, AssertionError) as e:  # settings the config.json check missed
            raise CheckpointError(
                f"the checkpoint in {self.checkpoints.directory} does not fit this model "
                f"({checkpoints.first_line(e)}): pass the flags it was trained with, or "
                "another --run_dir") from None
        if path and self.grid_schedule is not None:
            self.grid_schedule.forget()
        if path:
            self.log(f"resumed from {path} at step {self.step_value}")
        return self.step_value

    def save(self) -> Optional[str]:
        if not all(bool(tf.reduce_all(tf.math.is_finite(v))) for v in self.trainable_variables):
            self.log("not saving a checkpoint: the weights hold NaN/Inf")
            return None
        return self.checkpoints.save(self.step_value)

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

    # --- compiled functions --------------------------------------------------------------
    def make_train_step(self) -> Callable:
        return train_step.make_train_step(self)

    def make_render_fn(self) -> Callable:
        return train_step.make_render_fn(self)

    # --- occupancy grid ------------------------------------------------------------------
    def grid_density(self, points: tf.Tensor) -> tf.Tensor:
        """sigma [N] at points [N, 3]: the largest over the fields (each stage is pruned
        by the same grid, so a cell is kept where any field sees matter)."""
        sigmas = [f.density(points) for f in self.fields]
        return sigmas[0] if len(sigmas) == 1 else tf.reduce_max(tf.stack(sigmas), 0)

    @property
    def grid_points(self) -> int:
        """Density evaluations spent on grid refreshes in this process."""
        return 0 if self.grid_schedule is None else self.grid_schedule.points

    # --- training ------------------------------------------------------------------------
    def train(self, until: Optional[int] = None,
              max_seconds: Optional[float] = None) -> Dict[str, float]:
        """Train until step `until` (default cfg.train.max_steps), or until this call has
        spent max_seconds of training time (the step that crosses it is finished), resuming
        from the newest readable checkpoint; the chief holds the run directory's lock.

        Returns the last logged statistics plus steps_run, train_seconds (time in data and
        train steps only: no logging, images or checkpoints), seconds (wall time),
        bad_steps, all_masked_steps and stage_warnings. Per-step times are appended to
        self.step_times.
        """
        if not self.is_chief:
            return self._train(until, max_seconds)
        with self.lock:
            return self._train(until, max_seconds)

    def _train(self, until: Optional[int], max_seconds: Optional[float]) -> Dict[str, float]:
        t = self.cfg.train
        end = t.max_steps if until is None else min(until, t.max_steps)
        if t.fresh and not self._fresh_done:
            self.start_fresh()
        self._fresh_done = True
        start = self.restore() if self.step_value == 0 else self.step_value
        grid = self.grid_schedule
        t_grid = time.perf_counter()
        if grid is not None:
            # a run stopped between its step and that step's refresh: the refresh counts as
            # training time
            grid.catch_up(start)
        catch_up_seconds = time.perf_counter() - t_grid
        self.write_config()
        if start >= end:
            self.log(f"already at step {start} >= {end}: nothing to train")
            return {"steps_run": 0, "seconds": 0.0, "train_seconds": 0.0}
        if not self._announced:
            self._announced = True
            self.log(f"{self.scene.summary()}; method {self.cfg.render.method}; "
                     f"{devices.describe()}")
        dataset = rays.train_dataset(self._batcher_for, self.strategy,
                                     t.batch_size, start, end)
        # under auto, cheaper_occ's unpruned warm-up steps may run in bfloat16 (precision.py)
        warm = self.policy.warm_policy is not None and start < self.cfg.render.occ_warmup
        if self._train_step is None or self._step_warm != warm:
            self._train_step, self._step_warm = self.make_train_step(), warm
        if self._writer is None:
            self._writer = (tf.summary.create_file_writer(self.run_dir) if self.is_chief
                            else tf.summary.create_noop_writer())
        writer = self._writer
        stats: Dict[str, float] = {}
        window_t, window_steps, window_stats = time.perf_counter(), 0, []
        bad_run = 0
        t_begin = time.perf_counter()
        train_seconds = catch_up_seconds
        batches = iter(dataset)
        with checkpoints.SaveOnInterrupt(self.save, lambda: self.step_value,
                                         self.log), self.policy.using(warm):
            while True:
                t0 = time.perf_counter()
                try:
                    batch = next(batches)
                except StopIteration:
                    break
                out = {k: float(v) for k, v in self._train_step(batch).items()}
                step = self.step_value
                if warm and step >= self.cfg.render.occ_warmup:  # the grid prunes from here
                    warm = self.policy.set(False)
                    self._train_step, self._step_warm = self.make_train_step(), False
                if grid is not None:
                    if grid.due(step):  # part of the step's cost
                        grid.refresh(step)
                    out["occupied_fraction"] = grid.occupied_fraction
                dt = time.perf_counter() - t0
                train_seconds += dt
                self.step_times.append(dt)
                window_steps += 1
                if out["finite"] < 1:
                    bad_run = self.health.bad_step(writer, step, bad_run + 1, self.run_dir)
                    continue
                bad_run = 0
                self.health.watch(step, out)
                window_stats.append(out)
                time_up = max_seconds is not None and train_seconds >= max_seconds
                if step % t.log_every == 0 or step == end or time_up:
                    left = None if max_seconds is None else max(max_seconds - train_seconds, 0)
                    stats = self._log_window(writer, step, window_stats, window_t, window_steps,
                                             left)
                    window_t, window_steps, window_stats = time.perf_counter(), 0, []
                if t.image_every and step % t.image_every == 0:
                    self._log_images(writer, step)
                if t.ckpt_every and step % t.ckpt_every == 0:
                    self.save()
                if time_up:
                    break
            if bad_run == 0 and (not t.ckpt_every or self.step_value % t.ckpt_every):
                self.save()
        writer.flush()
        stats.update(steps_run=self.step_value - start, train_seconds=train_seconds,
                     seconds=time.perf_counter() - t_begin, grid_points=self.grid_points,
                     **self.health.counters())
        return stats

    def _batcher_for(self, batch_size: int) -> rays.RayBatcher:
        """The training-ray batcher of batch_size rays (cached: it holds the images)."""
        if self._batcher is None or self._batcher.batch_size != batch_size:
            self._batcher = rays.scene_batcher(self.scene, self.cfg.train, batch_size)
        return self._batcher

    def _log_window(self, writer, step, window, t_start, n_steps,
                    seconds_left: Optional[float] = None) -> Dict[str, float]:
        t = self.cfg.train
        sec_per_step = max(time.perf_counter() - t_start, 1e-9) / max(n_steps, 1)
        mean = summaries.window_means(window)
        lr = float(self.optimizer.learning_rate)
        summaries.write_scalars(writer, step, mean, {
            "lr": lr, "seconds_per_step": sec_per_step,
            "rays_per_second": t.batch_size / sec_per_step, **self.health.counters()})
        if mean:
            self.log(summaries.progress_line(step, t.max_steps, mean, sec_per_step,
                                             self.cfg.render.use_mask, self.grid is not None,
                                             seconds_left))
        mean.update(seconds_per_step=sec_per_step, lr=lr)
        return mean

    def _log_images(self, writer, step) -> None:
        views.log_heldout_view(writer, step, self.render_pose, self.scene, self.depth_image)

    # --- rendering and evaluation --------------------------------------------------------
    def render_pose(self, c2w: np.ndarray) -> Dict[str, np.ndarray]:
        """One whole image from pose c2w [4, 4]: see views.render_pose."""
        if self._render_fn is None:
            self._render_fn = self.make_render_fn()
        with self.policy.using(False):  # traced (once) in the run's policy
            return views.render_pose(self._render_fn, self.scene, self.cfg.render.chunk, c2w)

    def depth_image(self, depth: np.ndarray) -> np.ndarray:
        return views.depth_image(depth, self.near, self.far)

    def evaluate(self, split: str = "test", out_dir: Optional[str] = None,
                 max_images: int = 0, with_lpips: bool = True, write: bool = True,
                 indices: Optional[Sequence[int]] = None, nets=("vgg", "alex")) -> Dict:
        """Render and score a split: see views.evaluate."""
        return views.evaluate(self.render_pose, self.scene, self.run_dir, self.step_value,
                              split=split, out_dir=out_dir, max_images=max_images,
                              with_lpips=with_lpips, write=write, indices=indices, nets=nets)
