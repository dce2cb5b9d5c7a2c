"""cheaper_occ: Cheaper-NeRF whose samples an occupancy grid prunes before the MLP
(rendering/occupancy.py, docs/empty-space.md)."""

from __future__ import annotations

from typing import List

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.methods import hooks
from cheaper_nerf_tf.methods.base import register
from cheaper_nerf_tf.methods.cheaper import CheaperNeRF
from cheaper_nerf_tf.rendering import estimators, marching, occupancy


class CheaperOcc(CheaperNeRF):
    """Cheaper-NeRF with an occupancy grid over the scene box: rays clipped to the box,
    the grid refreshed from the field's density after --occ_warmup steps; n_samples
    per ray by default (--render_step=0), or samples along the grid."""

    name = "cheaper_occ"
    defaults = {"ray_clip": "aabb", "occ_warmup": 200, "render_step": 0.0}
    grid = True
    shape_groups = frozenset({"grid"})
    # under --precision=auto the unpruned warm-up may run in bfloat16 (training/precision.py)
    bf16_warmup = True

    def validate(self, cfg: Config) -> None:
        super().validate(cfg)
        r = cfg.render
        if r.render_step != 0 and r.n_importance > 0:
            raise ConfigError(f"--method={self.name} samples along the grid (--render_step), "
                              "which has no fine stage: set --n_importance=0, or "
                              "--render_step=0 for n_samples per ray with a fine stage")

    def build_grid(self, cfg: Config, scene, box) -> occupancy.OccupancyGrid:
        """The grid over box [2, 3]. Its threshold is on opacity over the interval an MLP
        point stands for: k marching steps (--render_step), or with n_samples per ray the
        coarse stage's pooled spacing (far - near) k / n_samples."""
        r = cfg.render
        k = r.stage_pool_factor("coarse")
        step = (marching.step_for(r, box) * k if r.marches(box)
                else (scene.far - scene.near) * k / r.n_samples)
        return occupancy.OccupancyGrid(box, r.occ_resolution, threshold=r.occ_threshold,
                                       decay=r.occ_decay, step_size=step, name="grid")

    def build_sampler(self, cfg: Config, scene, box, step) -> estimators.OccupancyEstimator:
        """The grid's sampler (estimators.grid_sampler): along the grid with
        --render_step, else --n_samples per ray (coarse-to-fine with --n_importance)
        pruned to it."""
        return estimators.grid_sampler(self.build_grid(cfg, scene, box), cfg.render, box,
                                       seed=cfg.train.seed)

    def hooks(self, trainer) -> List[hooks.Hook]:
        """The grid's refresh on its schedule and, where the warm-up runs in another
        precision, the switch back at the first refresh."""
        out: List[hooks.Hook] = [hooks.GridRefresh(trainer.sampler, trainer.grid_density)]
        if trainer.policy.warm_policy is not None:
            out.append(hooks.WarmupPrecision(trainer.policy, trainer.cfg.render.occ_warmup,
                                             trainer.retrace))
        return out


register(CheaperOcc())
