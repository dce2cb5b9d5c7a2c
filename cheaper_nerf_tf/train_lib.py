"""Trainer: the training loop, checkpoints, summaries, evaluation and rendering.

tf.function is applied here only (make_train_step, make_render_fn), so every other
module runs eagerly in tests.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from typing import Callable, Dict, List, Optional, Sequence

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf import devices, metrics, occupancy, pipeline, rays
from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.datasets import Scene, load_scene
from cheaper_nerf_tf.errors import ConfigError, TrainingDiverged, UserError
from cheaper_nerf_tf.model import NeRFField

Logger = Callable[[str], None]


def default_run_dir(cfg: Config) -> str:
    return os.path.join("runs", f"{cfg.data.scene}-{cfg.render.method}")


def build_field(cfg: Config, stage: str, policy: str) -> NeRFField:
    m = cfg.model
    fine = stage == "fine"
    n = cfg.render.n_samples + (cfg.render.n_importance if fine else 0)
    field = NeRFField(depth=m.netdepth_fine if fine else m.netdepth,
                      width=m.netwidth_fine if fine else m.netwidth, skips=m.skips,
                      use_viewdirs=m.use_viewdirs, multires=m.multires,
                      multires_views=m.multires_views,
                      pool_factor=cfg.render.stage_pool_factor(stage),
                      density_activation=m.density_activation, dtype=policy, name=stage)
    return field.build_for(n)


def scene_box(cfg: Config, scene: Scene) -> Optional[np.ndarray]:
    """[2, 3] the box rays are clipped to and the grid covers: --aabb, else the scene's."""
    if cfg.render.aabb:
        return np.asarray(cfg.render.aabb, np.float32).reshape(2, 3)
    return None if scene.aabb is None else np.asarray(scene.aabb, np.float32).reshape(2, 3)


def build_grid(cfg: Config, scene: Scene, box: np.ndarray) -> occupancy.OccupancyGrid:
    """The occupancy grid of cheaper_occ over box [2, 3].

    Its threshold is on opacity over the coarse stage's pooled sample spacing,
    (far - near) k / n_samples: the interval a kept sample stands for.
    """
    r = cfg.render
    step = (scene.far - scene.near) * r.stage_pool_factor("coarse") / r.n_samples
    return occupancy.OccupancyGrid(box, r.occ_resolution, threshold=r.occ_threshold,
                                   decay=r.occ_decay, step_size=step, name="grid")


def make_optimizer(cfg: Config) -> keras.optimizers.Optimizer:
    """Adam with the reference's decay: lr = lrate * 0.1 ** (step / lrate_decay_steps)."""
    t = cfg.train
    schedule = keras.optimizers.schedules.ExponentialDecay(t.lrate, t.lrate_decay_steps, 0.1)
    opt = keras.optimizers.Adam(learning_rate=schedule)
    if t.precision == "mixed_float16":
        opt = keras.optimizers.LossScaleOptimizer(opt)
    return opt


class Trainer:
    """Owns a run: scene, fields, optimizer, checkpoints and the run directory."""

    def __init__(self, config: Config, scene: Optional[Scene] = None,
                 log: Logger = print):
        self.cfg = config.validate()
        self.log = log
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
        self.checkpoint = tf.train.Checkpoint(**objects)
        ckpt_dir = os.path.join(self.run_dir, "checkpoints")
        if not self.is_chief:  # workers write to a throwaway folder (TF's convention)
            ckpt_dir = os.path.join(self.run_dir, f"worker_tmp_{devices.task_id()}")
        self.manager = tf.train.CheckpointManager(self.checkpoint, ckpt_dir,
                                                  max_to_keep=self.cfg.train.keep_checkpoints)
        self._train_step = None
        self._render_fn = None
        self._refresh_fns: Dict[bool, Callable] = {}
        self._occupied_fraction: Optional[float] = None
        self.grid_points = 0  # density evaluations spent on grid refreshes
        self._batcher = None
        self._writer = None
        self.step_times: List[float] = []
        self.bad_steps = 0
        self.all_masked_steps = 0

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
        """Restore the latest checkpoint if there is one; returns the step."""
        path = self.manager.latest_checkpoint
        if path:
            self.checkpoint.restore(path).assert_existing_objects_matched()
            self._occupied_fraction = None
            self.log(f"resumed from {path} at step {self.step_value}")
        return self.step_value

    def save(self) -> Optional[str]:
        if not all(bool(tf.reduce_all(tf.math.is_finite(v))) for v in self.trainable_variables):
            self.log("not saving a checkpoint: the weights hold NaN/Inf")
            return None
        return self.manager.save(checkpoint_number=self.step_value)

    def write_config(self) -> None:
        os.makedirs(self.run_dir, exist_ok=True)
        resolved = self.cfg.to_dict()
        resolved["device"] = devices.describe()
        resolved["scene_summary"] = self.scene.summary()
        with open(os.path.join(self.run_dir, "config.json"), "w") as f:
            json.dump(resolved, f, indent=2, sort_keys=True)

    # --- compiled functions --------------------------------------------------------------
    def make_train_step(self) -> Callable:
        """The compiled train step: one optimizer update on one global ray batch.

        Each replica renders its share of the batch and computes gradients of its loss
        divided by the number of replicas; the gradients are summed across replicas in
        cross-replica context (so the update is that of the global mean loss) and applied
        once, unless the loss or any gradient is non-finite: then the step is skipped
        (finite = 0 in the returned metrics). Applying in cross-replica context keeps the
        skip a plain tf.cond, with no synchronisation inside a branch.
        """
        cfg, strategy = self.cfg, self.strategy
        replicas = strategy.num_replicas_in_sync
        float16 = cfg.train.precision == "mixed_float16"
        variables = self.trainable_variables

        def replica_step(batch):
            ctx = tf.distribute.get_replica_context()
            replica = tf.cast(ctx.replica_id_in_sync_group, tf.int64)
            seed = tf.stack([tf.constant(cfg.train.seed, tf.int64),
                             self.step * replicas + replica + 1])
            with tf.GradientTape() as tape:
                out = pipeline.render_rays(self.coarse, self.fine, batch, self.near, self.far,
                                           self.background, cfg.render, seed=seed,
                                           noise_std=cfg.model.raw_noise_std,
                                           grid=self.grid, aabb=self.aabb)
                target = batch["rgb"]
                losses = {s: tf.reduce_mean(tf.square(o["rgb"] - target))
                          for s, o in out.items()}
                loss = tf.add_n(list(losses.values()))
                scaled = loss / replicas
                if float16:
                    scaled = self.optimizer.scale_loss(scaled)
            grads = tape.gradient(scaled, variables)
            stats = {"loss": loss}
            for s, stage_loss in losses.items():
                stats[f"psnr_{s}"] = metrics.mse_to_psnr(stage_loss)
            points = tf.add_n([tf.cast(o["points"], tf.float32) for o in out.values()])
            kept = tf.add_n([tf.cast(o["kept"], tf.float32) for o in out.values()])
            stats["mlp_points"] = points
            stats["kept_fraction"] = kept / points
            stats["coarse_kept"] = tf.cast(out["coarse"]["kept"], tf.float32)
            return stats, grads

        def step_fn(batch):
            per_replica, per_replica_grads = strategy.run(replica_step, args=(batch,))
            stats = {k: strategy.reduce(tf.distribute.ReduceOp.MEAN, v, axis=None)
                     for k, v in per_replica.items()}
            for k in ("mlp_points", "coarse_kept"):  # totals over replicas, not means
                stats[k] = stats[k] * replicas
            grads = [strategy.reduce(tf.distribute.ReduceOp.SUM, g, axis=None)
                     for g in per_replica_grads]
            finite = tf.math.is_finite(stats["loss"])
            if not float16:  # LossScaleOptimizer checks (and skips) scaled gradients itself
                for g in grads:
                    finite = tf.logical_and(finite, tf.reduce_all(tf.math.is_finite(g)))
            tf.cond(finite, lambda: self._apply(grads, variables), lambda: tf.no_op())
            stats["finite"] = tf.cast(finite, tf.float32)
            self.step.assign_add(1)
            return stats

        return tf.function(step_fn, reduce_retracing=True)

    # --- occupancy grid ------------------------------------------------------------------
    def grid_density(self, points: tf.Tensor) -> tf.Tensor:
        """sigma [N] at points [N, 3]: the largest over the fields (each stage is pruned
        by the same grid, so a cell is kept where any field sees matter)."""
        sigmas = [f.density(points) for f in self.fields]
        return sigmas[0] if len(sigmas) == 1 else tf.reduce_max(tf.stack(sigmas), 0)

    def refresh_due(self, step: int) -> bool:
        r = self.cfg.render
        return (self.grid is not None and step >= r.occ_warmup
                and (step - r.occ_warmup) % r.occ_update_every == 0)

    def refreshes_due(self, step: int) -> int:
        """How many refreshes a run has made by the end of step `step` (the steps
        refresh_due marks in 1..step)."""
        r = self.cfg.render
        if self.grid is None or step < r.occ_warmup:
            return 0
        n = (step - r.occ_warmup) // r.occ_update_every + 1
        return n - 1 if r.occ_warmup == 0 else n  # step 0 is never trained

    def refresh_grid(self) -> Dict[str, float]:
        """One grid refresh from the fields' density: every cell the first time, then a
        random subset (--occ_update_fraction). Deterministic in (seed, step)."""
        full = int(self.grid.refreshes.numpy()) == 0
        if full not in self._refresh_fns:
            fraction = 1.0 if full else self.cfg.render.occ_update_fraction
            self._refresh_fns[full] = tf.function(
                lambda seed: self.grid.refresh(self.grid_density, seed, fraction=fraction))
        seed = tf.constant([self.cfg.train.seed, 1_000_003 + self.step_value], tf.int64)
        out = {k: float(v) for k, v in self._refresh_fns[full](seed).items()}
        self.grid_points += int(out["points"])
        self._occupied_fraction = out["occupied_fraction"]
        return out

    @property
    def occupied_fraction(self) -> float:
        """The grid's occupied fraction; it changes only at refreshes (and restores), so
        it is read from the grid once and then kept, not read back every step."""
        if self._occupied_fraction is None:
            self._occupied_fraction = float(self.grid.occupied_fraction())
        return self._occupied_fraction

    def _apply(self, grads, variables):
        self.optimizer.apply(grads, variables)
        return tf.no_op()

    def make_render_fn(self) -> Callable:
        """Compiled deterministic rendering of a chunk of rays [C, 3] (no retracing)."""
        spec = tf.TensorSpec([None, 3], tf.float32)

        @tf.function(input_signature=[spec, spec, spec])
        def render_chunk(origins, directions, viewdirs):
            out = pipeline.render_rays(self.coarse, self.fine,
                                       {"origins": origins, "directions": directions,
                                        "viewdirs": viewdirs},
                                       self.near, self.far, self.background, self.cfg.render,
                                       grid=self.grid, aabb=self.aabb)
            res = dict(pipeline.final(out))
            res["points"] = tf.add_n([tf.cast(o["points"], tf.int64) for o in out.values()])
            res["kept"] = tf.add_n([tf.cast(o["kept"], tf.int64) for o in out.values()])
            return {k: res[k] for k in ("rgb", "depth", "disp", "acc", "points", "kept")}

        return render_chunk

    # --- rendering -----------------------------------------------------------------------
    def render_pose(self, c2w: np.ndarray) -> Dict[str, np.ndarray]:
        """Render one whole image from a camera-to-world pose, in chunks of rays.

        Returns rgb [H, W, 3], depth, disp, acc [H, W], and points / kept (totals).
        """
        if self._render_fn is None:
            self._render_fn = self.make_render_fn()
        s = self.scene
        o, d = rays.image_rays(s.height, s.width, s.focal, c2w)
        o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
        v = tf.math.l2_normalize(d, -1)
        if s.ndc:
            o, d = rays.ndc_rays(s.height, s.width, s.focal, 1.0, o, d)
        chunk = self.cfg.render.chunk
        parts: Dict[str, list] = {}
        for i in range(0, int(o.shape[0]), chunk):
            res = self._render_fn(o[i:i + chunk], d[i:i + chunk], v[i:i + chunk])
            for k, val in res.items():
                parts.setdefault(k, []).append(val.numpy())
        out = {k: np.concatenate(parts[k]).reshape(s.height, s.width, -1).squeeze(-1)
               if k != "rgb" else np.concatenate(parts[k]).reshape(s.height, s.width, 3)
               for k in ("rgb", "depth", "disp", "acc")}
        out["points"] = int(sum(parts["points"]))
        out["kept"] = int(sum(parts["kept"]))
        return out

    def depth_image(self, depth: np.ndarray) -> np.ndarray:
        """Depth mapped to [0, 1] between the scene's near and far bounds, for viewing."""
        lo, hi = self.near, self.far
        return np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0)

    # --- training ------------------------------------------------------------------------
    def train(self, until: Optional[int] = None) -> Dict[str, float]:
        """Train until step `until` (default cfg.train.max_steps), resuming from the latest
        checkpoint.

        Returns the last logged statistics plus steps_run, train_seconds (time in data and
        train steps only: no logging, images or checkpoints), seconds (wall time),
        bad_steps and all_masked_steps. Per-step times are appended to self.step_times.
        """
        t = self.cfg.train
        end = t.max_steps if until is None else min(until, t.max_steps)
        start = self.restore() if self.step_value == 0 else self.step_value
        if self.grid is not None and int(self.grid.refreshes.numpy()) < self.refreshes_due(start):
            self.refresh_grid()  # a run stopped between its step and that step's refresh
        self.write_config()
        s = self.scene
        if start >= end:
            self.log(f"already at step {start} >= {end}: nothing to train")
            return {"steps_run": 0, "seconds": 0.0, "train_seconds": 0.0}
        if start == 0 or until is None:
            self.log(f"{s.summary()}; method {self.cfg.render.method}; {devices.describe()}")
        dataset = self._dataset(start, end)
        if self._train_step is None:
            self._train_step = self.make_train_step()
        if self._writer is None:
            self._writer = (tf.summary.create_file_writer(self.run_dir) if self.is_chief
                            else tf.summary.create_noop_writer())
        writer = self._writer
        stats: Dict[str, float] = {}
        window_t, window_steps, window_stats = time.perf_counter(), 0, []
        bad_run = 0
        t_begin = time.perf_counter()
        train_seconds = 0.0
        batches = iter(dataset)
        with _graceful_interrupt(self):
            while True:
                t0 = time.perf_counter()
                try:
                    batch = next(batches)
                except StopIteration:
                    break
                out = {k: float(v) for k, v in self._train_step(batch).items()}
                step = self.step_value
                if self.refresh_due(step):  # part of the step's cost
                    self.refresh_grid()
                if self.grid is not None:
                    out["occupied_fraction"] = self.occupied_fraction
                dt = time.perf_counter() - t0
                train_seconds += dt
                self.step_times.append(dt)
                window_steps += 1
                if out["finite"] < 1:
                    bad_run += 1
                    self.bad_steps += 1
                    self.log(f"step {step}: non-finite loss or gradient, update skipped "
                             f"({bad_run} in a row, {self.bad_steps} in all)")
                    with writer.as_default(step=step):
                        tf.summary.scalar("train/bad_steps", self.bad_steps)
                    if bad_run >= t.max_bad_steps:
                        raise TrainingDiverged(
                            f"{bad_run} consecutive steps had a NaN/Inf loss or gradient at "
                            f"step {step}; the last good checkpoint is kept in {self.run_dir}: "
                            "lower --lrate, or use --precision=float32")
                    continue
                bad_run = 0
                if self.cfg.render.use_mask and out["coarse_kept"] == 0:
                    self.all_masked_steps += 1
                    if self.all_masked_steps == 1 or self.all_masked_steps % 100 == 0:
                        why = (" (or the occupancy grid pruned them: see "
                               "train/occupied_fraction)" if self.grid is not None else "")
                        self.log(f"step {step}: the density mask dropped every coarse sample"
                                 f"{why} ({self.all_masked_steps} such steps): sigma is 0 "
                                 "everywhere on this batch, so the loss has no density "
                                 "gradient; if this persists use --density_activation=softplus")
                window_stats.append(out)
                if step % t.log_every == 0 or step == end:
                    stats = self._log_window(writer, step, window_stats, window_t, window_steps)
                    window_t, window_steps, window_stats = time.perf_counter(), 0, []
                if t.image_every and step % t.image_every == 0:
                    self._log_images(writer, step)
                if t.ckpt_every and step % t.ckpt_every == 0:
                    self.save()
            if bad_run == 0 and (not t.ckpt_every or self.step_value % t.ckpt_every):
                self.save()
        writer.flush()
        stats.update(steps_run=self.step_value - start, train_seconds=train_seconds,
                     seconds=time.perf_counter() - t_begin, bad_steps=self.bad_steps,
                     all_masked_steps=self.all_masked_steps, grid_points=self.grid_points)
        return stats

    def _make_batcher(self, batch_size: int) -> rays.RayBatcher:
        s, t = self.scene, self.cfg.train
        train_idx = s.splits["train"]
        return rays.RayBatcher(s.images[train_idx], s.poses[train_idx], s.focal,
                               batch_size=batch_size, seed=t.seed,
                               precrop_iters=t.precrop_iters, precrop_frac=t.precrop_frac,
                               ndc_near=1.0 if s.ndc else None)

    def _dataset(self, start: int, end: int):
        """Ray batches for steps [start, end): one global batch per step on one device;
        with several replicas, each replica draws its own share of the global batch."""
        keys = ("origins", "directions", "viewdirs", "rgb")
        replicas = self.strategy.num_replicas_in_sync
        if replicas == 1:
            if self._batcher is None:
                self._batcher = self._make_batcher(self.cfg.train.batch_size)
            return self._batcher.dataset(start, end).map(lambda b: {k: b[k] for k in keys})
        if self.cfg.train.batch_size % replicas:
            raise UserError(f"--batch_size={self.cfg.train.batch_size} does not split over "
                            f"{replicas} replicas: use a multiple of {replicas}")

        def dataset_fn(ctx: tf.distribute.InputContext):
            per_replica = ctx.get_per_replica_batch_size(self.cfg.train.batch_size)
            local = replicas // ctx.num_input_pipelines
            ds = self._make_batcher(per_replica).dataset(
                start, end, per_step=local, pipeline=ctx.input_pipeline_id,
                num_pipelines=ctx.num_input_pipelines)
            return ds.map(lambda b: {k: b[k] for k in keys})

        return self.strategy.distribute_datasets_from_function(dataset_fn)

    def _log_window(self, writer, step, window, t_start, n_steps):
        t = self.cfg.train
        dt = max(time.perf_counter() - t_start, 1e-9)
        mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]} if window else {}
        sec_per_step = dt / max(n_steps, 1)
        lr = float(self.optimizer.learning_rate)
        with writer.as_default(step=step):
            for k in ("loss", "psnr_coarse", "psnr_fine", "kept_fraction", "mlp_points",
                      "occupied_fraction"):
                if k in mean:
                    tf.summary.scalar(f"train/{k}", mean[k])
            tf.summary.scalar("train/lr", lr)
            tf.summary.scalar("train/seconds_per_step", sec_per_step)
            tf.summary.scalar("train/rays_per_second", t.batch_size / sec_per_step)
            tf.summary.scalar("train/all_masked_steps", self.all_masked_steps)
            tf.summary.scalar("train/bad_steps", self.bad_steps)
        psnr_key = "psnr_fine" if "psnr_fine" in mean else "psnr_coarse"
        eta = (t.max_steps - step) * sec_per_step
        extra = (f" kept {mean['kept_fraction']:.3f}" if self.cfg.render.use_mask and mean
                 else "")
        if self.grid is not None and mean:
            extra += (f" MLP points {mean['mlp_points']:.0f} occupied "
                      f"{mean['occupied_fraction']:.3f}")
        if mean:
            coarse = (f" (coarse {mean['psnr_coarse']:.2f})" if psnr_key == "psnr_fine" else "")
            self.log(f"step {step}/{t.max_steps} loss {mean['loss']:.5f} psnr "
                     f"{mean[psnr_key]:.2f}{coarse}{extra} {1 / sec_per_step:.2f} it/s "
                     f"ETA {_fmt_seconds(eta)}")
        mean.update(seconds_per_step=sec_per_step, lr=lr)
        return mean

    def _log_images(self, writer, step) -> None:
        split = "val" if len(self.scene.splits.get("val", [])) else "test"
        idx = self.scene.splits[split][0]
        out = self.render_pose(self.scene.poses[idx])
        target = self.scene.images[idx]
        with writer.as_default(step=step):
            tf.summary.image("heldout/rgb", np.stack([out["rgb"], target])[:, ...], step=step,
                             max_outputs=2)
            tf.summary.image("heldout/depth", self.depth_image(out["depth"])[None, ..., None])
            tf.summary.image("heldout/acc", out["acc"][None, ..., None])
            tf.summary.scalar("heldout/psnr", metrics.psnr(np.clip(out["rgb"], 0, 1), target))

    # --- evaluation ----------------------------------------------------------------------
    def evaluate(self, split: str = "test", out_dir: Optional[str] = None,
                 max_images: int = 0, with_lpips: bool = True, write: bool = True,
                 indices: Optional[Sequence[int]] = None, nets=("vgg", "alex")) -> Dict:
        """Render a split, score it, and write metrics.json and PNGs into out_dir.

        indices: positions within the split to score (default: the first max_images, or
        all). Returns the metrics.json dict; "per_image" holds each image's scores and
        "images" (not written) the rendered rgb arrays.
        """
        import imageio.v3 as iio

        if split not in self.scene.splits or not len(self.scene.splits[split]):
            raise UserError(f"the scene has no '{split}' split: use one of "
                            f"{', '.join(k for k, v in self.scene.splits.items() if len(v))}")
        idx = self.scene.splits[split]
        if indices is not None:
            idx = idx[np.asarray(indices, int)]
        elif max_images:
            idx = idx[:max_images]
        out_dir = out_dir or os.path.join(self.run_dir, f"eval_{split}")
        if write:
            os.makedirs(out_dir, exist_ok=True)
        per_image, seconds, points, kept, images = [], 0.0, 0, 0, []
        for n, i in enumerate(idx):
            t0 = time.perf_counter()
            out = self.render_pose(self.scene.poses[i])
            seconds += time.perf_counter() - t0
            pred = np.clip(out["rgb"], 0.0, 1.0)
            target = self.scene.images[i]
            images.append(pred)
            m = metrics.image_metrics(pred, target, with_lpips=with_lpips, nets=nets)
            m["index"] = int(i)
            per_image.append(m)
            points += out["points"]
            kept += out["kept"]
            if write:
                iio.imwrite(os.path.join(out_dir, f"{n:03d}_rgb.png"), _to_uint8(pred))
                iio.imwrite(os.path.join(out_dir, f"{n:03d}_depth.png"),
                            _to_uint8(self.depth_image(out["depth"])))
        keys = [k for k in per_image[0] if k != "index"]
        result = {"split": split, "num_images": len(idx), "step": self.step_value,
                  **{k: float(np.mean([p[k] for p in per_image])) for k in keys},
                  "seconds_per_image": seconds / len(idx),
                  "mlp_points_per_image": points / len(idx),
                  "kept_fraction": kept / max(points, 1),
                  "per_image": per_image}
        if write:
            with open(os.path.join(out_dir, "metrics.json"), "w") as f:
                json.dump(result, f, indent=2)
            with open(os.path.join(self.run_dir, "metrics.json"), "w") as f:
                json.dump(result, f, indent=2)
        result["images"] = images
        return result


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _fmt_seconds(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class _graceful_interrupt:
    """Ctrl-C or SIGTERM during training saves a checkpoint before the run stops."""

    def __init__(self, trainer: Trainer):
        self.trainer = trainer
        self.previous = None

    def __enter__(self):
        def on_term(signum, frame):
            raise KeyboardInterrupt
        try:
            self.previous = signal.signal(signal.SIGTERM, on_term)
        except ValueError:  # not the main thread
            self.previous = None
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)
        if exc_type is KeyboardInterrupt:
            path = self.trainer.save()
            self.trainer.log(f"interrupted at step {self.trainer.step_value}; saved {path}; "
                             "run the same command again to resume")
        return False
