"""A run's model side: what rendering, evaluation and export need, without an optimizer.

    load_run(config) -> Run    the fields and grid of a run folder's newest readable
                               checkpoint (one-line error when there is none)

A Run builds from a resolved config (setup.py: the method's defaults, the auto
choices, the scene and its box): its method (cheaper_nerf_tf/methods) builds the
fields, the sampler (an occupancy grid, proposal networks, or neither) and the
optimizer; the Run adds the step counter and restores them from <run_dir>/checkpoints;
it renders whole images and scores splits.
The Trainer (trainer.py) is a Run that also owns an optimizer, the run folder's lock
and the training loop.
"""

from __future__ import annotations

import os
from typing import Callable, Dict, List, Optional, Sequence, Union

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.data import Scene
from cheaper_nerf_tf.errors import CheckpointError, UserError
from cheaper_nerf_tf.evaluation import scoring
from cheaper_nerf_tf.rendering import images
from cheaper_nerf_tf.rendering.appearance import PhotoColour
from cheaper_nerf_tf.training import checkpoints, devices, precision, rundir, train_step
from cheaper_nerf_tf.training.setup import RunSetup, resolve

Logger = Callable[[str], None]

# the longer side of the views a CPU run renders for a person (--view_factor=0)
VIEW_SIDE = 200


def default_run_dir(cfg: Config) -> str:
    return rundir.default_run_dir(cfg.data.scene, cfg.render.method)


class FieldWeights(tf.Module):
    """Every variable of a run's fields and of its sampler's networks, keyed
    '<stage>:<variable path>' (stages coarse, fine, and the sampler's names, such as
    proposal_<round>): the checkpoint entry they are saved and restored through."""

    def __init__(self, run: "Run"):
        super().__init__(name=checkpoints.WEIGHTS)
        nets = [("coarse", run.coarse), ("fine", run.fine)] + run.sampler.networks() + [
            ("appearance", run.appearance)]
        self.variables_by_path = {f"{stage}:{v.path}": v for stage, net in nets
                                  if net is not None for v in net.weights}


class Run:
    """The scene, fields, sampler and step of one run folder, and their checkpoints."""

    def __init__(self, config: Union[Config, RunSetup], scene: Optional[Scene] = None,
                 log: Logger = print):
        """Build from a RunSetup (setup.resolve); a Config is resolved first, with scene
        (None: loaded from the config)."""
        s = config if isinstance(config, RunSetup) else resolve(config, scene, log)
        self.method, self.cfg, self.log = s.method, s.cfg, log
        self.precision_choice = s.precision_choice
        self.scene, self.aabb = s.scene, s.aabb
        self.run_dir = self.cfg.train.run_dir or default_run_dir(self.cfg)
        self.strategy = devices.make_strategy(self.cfg.train.strategy)
        self.is_chief = devices.is_chief(self.strategy)
        self.background = tf.constant(self.scene.background, tf.float32)
        self.near, self.far = float(self.scene.near), float(self.scene.far)
        # one seed fixes the weight initialisation too (ray batches and samples are
        # stateless functions of the seed and the step)
        keras.utils.set_random_seed(self.cfg.train.seed)
        with self.strategy.scope():
            policy = self.cfg.train.precision
            self.coarse = self.method.build_field(self.cfg, "coarse", policy, self.aabb)
            self.fine = (self.method.build_field(self.cfg, "fine", policy, self.aabb)
                         if self.cfg.render.n_importance > 0 else None)
            self.step = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
            self.sampler = self.method.build_sampler(self.cfg, self.scene, self.aabb,
                                                     self.step)
            self.appearance = (PhotoColour(len(self.scene.splits["train"]))
                               if self.cfg.train.appearance else None)
        self.checkpoints = self._checkpoint_store()
        self.policy = precision.PolicySwitch(self.fields, s.warm_policy,
                                             self.cfg.train.precision)
        self._chunk_renderer = None

    def _checkpoint_objects(self) -> Dict[str, object]:
        """What a checkpoint holds; the names are the checkpoint's variable paths, which a
        run trained by an older version must still find (tests/test_layout.py).

        Keras 3 layers do not expose their variables to tf.train.Checkpoint, so the
        fields' variables have their own entry, `weights` (FieldWeights). Checkpoints
        written before it held them only through the optimizer (_legacy_objects)."""
        # first, so that the variables are stored under weights/ (each is stored once)
        return {checkpoints.WEIGHTS: FieldWeights(self), **self._legacy_objects()}

    def _legacy_objects(self) -> Dict[str, object]:
        objects = {"step": self.step, "coarse": self.coarse}
        if self.fine is not None:
            objects["fine"] = self.fine
        objects.update(self.sampler.checkpoint_objects())  # the grid, where there is one
        return objects

    def _legacy_checkpoint(self) -> tf.train.Checkpoint:
        """How an older checkpoint restores the fields: through an optimizer built for
        them (a Run has none of its own: this one is thrown away)."""
        with self.strategy.scope():
            optimizer = self.method.make_optimizer(self.cfg, self.trainable_variables)
            optimizer.build(self.trainable_variables)
        return tf.train.Checkpoint(**self._legacy_objects(), optimizer=optimizer)

    def _checkpoint_store(self) -> checkpoints.CheckpointStore:
        ckpt_dir = os.path.join(self.run_dir, "checkpoints")
        if not self.is_chief:  # workers write to a throwaway folder (TF's convention)
            ckpt_dir = os.path.join(self.run_dir, f"worker_tmp_{devices.task_id()}")
        return checkpoints.CheckpointStore(tf.train.Checkpoint(**self._checkpoint_objects()),
                                           ckpt_dir, self.cfg.train.keep_checkpoints, self.log,
                                           legacy=self._legacy_checkpoint)

    # --- state ---------------------------------------------------------------------------
    @property
    def fields(self) -> List[keras.Model]:
        return [f for f in (self.coarse, self.fine) if f is not None]

    @property
    def grid(self):
        """The sampler's occupancy grid, or None (the benchmark and tools read it)."""
        return getattr(self.sampler, "grid", None)

    @property
    def step_value(self) -> int:
        """The global step as a Python int (also for a MirroredVariable)."""
        return int(self.step.numpy())

    @property
    def trainable_variables(self):
        """The fields' and then the sampler's (the train step's order)."""
        return [v for f in self.fields for v in f.trainable_variables] + \
            self.context.trainable_variables

    @property
    def context(self) -> train_step.RenderContext:
        return train_step.RenderContext(self.near, self.far, self.background, self.aabb,
                                        self.sampler, self.appearance)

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
        if path:
            self.log(f"resumed from {path} at step {self.step_value}")
        return self.step_value

    # --- rendering and evaluation --------------------------------------------------------
    def make_chunk_renderer(self) -> Callable:
        return train_step.make_chunk_renderer(self.cfg, self.coarse, self.fine, self.context)

    def set_bounds(self, near: float, far: float) -> None:
        """Render rays from near to far from now on (a probe of where along them the
        opacity lies: experiments/orbit_fog.py); the next render traces again."""
        self.near, self.far = float(near), float(far)
        self._chunk_renderer = None

    def render_image(self, c2w: np.ndarray, camera=None) -> Dict[str, np.ndarray]:
        """One whole image from pose c2w [4, 4]: see images.render_image. camera: a
        Scene-like size and focal (default the scene's; e.g. scene.downscaled(f))."""
        if self._chunk_renderer is None:
            renderer = self.make_chunk_renderer()
            with self.policy.using(False):  # traced once, in the run's policy
                renderer.get_concrete_function()
            # later calls reuse that trace and leave the policy alone: a viewer thread
            # renders beside the training loop
            self._chunk_renderer = renderer
        return images.render_image(self._chunk_renderer, camera or self.scene,
                                   self.cfg.render.chunk, c2w)

    # rays per second of this process's latest training steps (None before any): the
    # evaluation's up-front estimate
    rays_per_second: Optional[float] = None

    def view_factor(self) -> int:
        """--view_factor, with 0 resolved: full size on a GPU; on a CPU the smallest
        factor that brings the longer side to VIEW_SIDE pixels or less."""
        f = self.cfg.train.view_factor
        if f:
            return f
        if tf.config.list_physical_devices("GPU"):
            return 1
        return max(1, -(-max(self.scene.height, self.scene.width) // VIEW_SIDE))

    def score_positions(self, split: str = "test") -> Optional[List[int]]:
        """The positions in `split` that make eval scores (None: the first
        --eval_max_images): every --eval_stride-th view, all where that leaves fewer than
        25. The end of make train scores the same ones."""
        if self.cfg.train.eval_max_images:
            return None
        return scoring.quoted_positions(len(self.scene.splits.get(split, [])),
                                        self.cfg.train.eval_stride)

    def score(self, split: str = "test", out_dir: Optional[str] = None,
              with_lpips: bool = True, log: Optional[Logger] = None) -> Dict:
        """make eval's figure: the score_positions views at full size (metrics.json)."""
        return self.evaluate(split, out_dir=out_dir, max_images=self.cfg.train.eval_max_images,
                             indices=self.score_positions(split), with_lpips=with_lpips,
                             log=log)

    def preview(self, out_dir: str, factor: int, split: str = "test", max_images: int = 4,
                log: Optional[Logger] = None) -> int:
        """The first max_images views of a split at 1/factor size, unscored, into out_dir."""
        scene = self.scene.downscaled(factor)
        return scoring.preview(lambda c2w: self.render_image(c2w, scene), scene, out_dir,
                               split, max_images=max_images, log=log,
                               rays_per_second=self.rays_per_second)

    def depth_image(self, depth: np.ndarray) -> np.ndarray:
        return images.depth_image(depth, self.near, self.far, self.scene.kind == "360")

    def evaluate(self, split: str = "test", out_dir: Optional[str] = None,
                 max_images: int = 0, with_lpips: bool = True, write: bool = True,
                 indices: Optional[Sequence[int]] = None, nets=("vgg", "alex"),
                 factor: int = 1, log: Optional[Logger] = None) -> Dict:
        """Render and score a split at 1/factor of its size: see scoring.evaluate (log:
        its progress lines, default none)."""
        scene = self.scene.downscaled(factor)
        return scoring.evaluate(lambda c2w: self.render_image(c2w, scene), scene,
                                self.run_dir, self.step_value, split=split, out_dir=out_dir,
                                max_images=max_images, with_lpips=with_lpips, write=write,
                                indices=indices, nets=nets, log=log,
                                rays_per_second=self.rays_per_second)

    def grid_density(self, points: tf.Tensor) -> tf.Tensor:
        """sigma [N] at points [N, 3]: the largest over the fields (each stage is pruned
        by the same grid, so a cell is kept where any field sees matter); what the
        sampler's update refreshes from."""
        sigmas = [f.density(points) for f in self.fields]
        return sigmas[0] if len(sigmas) == 1 else tf.reduce_max(tf.stack(sigmas), 0)


def load_run(config: Union[Config, RunSetup], log: Logger = print) -> Run:
    """The run of config's run folder at its newest readable checkpoint (no optimizer, no
    lock: evaluating or rendering beside a training process is safe)."""
    run = Run(config, log=log)
    if not run.restore():
        raise UserError(f"no checkpoint in {run.checkpoints.directory}: train first (make "
                        "train with the same SCENE and METHOD), or set --run_dir")
    return run
