"""cheaper_hash: cheaper_occ's grid and density mask with Instant-NGP's hash-grid field
(fields/hash_field.py, docs/hash-field.md)."""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import keras
import numpy as np

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.fields.contraction import CONTRACTED_BOX
from cheaper_nerf_tf.fields.hash_field import HashField, bucket_of
from cheaper_nerf_tf.methods import hooks, optimizers
from cheaper_nerf_tf.methods.base import Logger, register
from cheaper_nerf_tf.methods.cheaper_occ import CheaperOcc

# the finest hash level resolves half a pixel of the training views, and never less than
# this (the thumbnail scenes' tuned value: lego_100 spans ~100 pixels, lego_200 ~210)
HASH_MIN_FINEST = 512


def pixels_across(scene, box: np.ndarray) -> float:
    """How many pixels of a training view the box's widest side spans: in NDC, where the
    image spans [-1, 1], side * W / 2; otherwise side * focal / the mean distance from
    the training cameras to the box's centre."""
    lo, hi = np.asarray(box, np.float64).reshape(2, 3)
    if scene.ndc:
        return float(max((hi[0] - lo[0]) * scene.width, (hi[1] - lo[1]) * scene.height) / 2)
    centres = scene.poses[scene.splits["train"], :3, 3]
    dist = float(np.linalg.norm(centres - (lo + hi) / 2, axis=-1).mean())
    return float((hi - lo).max() * scene.focal / max(dist, 1e-6))


def contraction_of(cfg: Config) -> str:
    """--contraction as the fields take it ('none' until a scene resolves 'auto')."""
    c = cfg.render.contraction
    return "none" if c == "auto" else c


def field_box(cfg: Config, box) -> np.ndarray:
    """[2, 3] the box a hash field's encoding spans: the scene's, or the contracted
    space's (fields/contraction.py) where points are contracted."""
    if contraction_of(cfg) != "none":
        return CONTRACTED_BOX
    return np.asarray(box, np.float32).reshape(2, 3)


def scene_hash_max_res(scene, box: np.ndarray) -> int:
    """--hash_max_res=0: the power of 2 at or above twice pixels_across (at least
    HASH_MIN_FINEST)."""
    need = 2.0 * pixels_across(scene, box)
    return int(max(HASH_MIN_FINEST, 2 ** int(np.ceil(np.log2(max(need, 1.0))))))


class CheaperHash(CheaperOcc):
    """The hash field over the scene box with its own optimizer (Instant-NGP's Adam), in
    float32, samples along the grid. Its defaults, each measured on lego_100
    (docs/hash-field.md): no pooling (better than 4 for this field), a 64-step warm-up
    (it learns the coarse shape sooner, and its unpruned steps are 5x dearer than
    pruned ones), the grid-following marcher (--render_step=-1, better than 64 samples
    per ray) in one piece per ray (its points are cheap enough that each piece's call
    costs more than early stopping saves: 4% of a lego_100 step, for 10% more points)."""

    name = "cheaper_hash"
    defaults = {"pool_factor": 1, "occ_warmup": 64, "render_step": -1.0, "march_segments": 1,
                "lrate": 1e-2, "weight_decay": 1e-6}
    shape_groups = frozenset({"grid", "hash"})
    fine_stage = False
    bf16_warmup = False

    def for_scene(self, cfg: Config, scene, box, log: Logger) -> Config:
        """--hash_max_res=0: the finest level from the scene (scene_hash_max_res)."""
        if cfg.hash.hash_max_res or box is None:
            return cfg
        res = scene_hash_max_res(scene, box)
        log(f"--hash_max_res=auto: {res} (the box spans {pixels_across(scene, box):.0f} "
            "pixels of a training view)")
        return cfg.replace(hash={"hash_max_res": res})

    def build_field(self, cfg: Config, stage: str, policy: str, box=None) -> HashField:
        """The field over box [2, 3], or over the contracted box where --contraction
        maps points first (a 360 scene)."""
        m = cfg.hash
        return HashField(field_box(cfg, box).reshape(-1), m.hash_levels, m.hash_features,
                         m.hash_log2_size, m.hash_min_res, m.hash_max_res, m.hash_hidden,
                         pool_factor=cfg.render.stage_pool_factor(stage), xla=m.hash_xla,
                         kernel=cfg.render.kernels, contraction=contraction_of(cfg),
                         release_steps=m.hash_release_steps, dtype=policy,
                         name=stage).build_for(cfg.render.n_samples)

    def make_optimizer(self, cfg: Config, variables: Sequence = ()) -> keras.optimizers.Optimizer:
        """Instant-NGP's Adam (--lrate on NeRF's decay, betas 0.9 and 0.99, eps 1e-15)
        with --weight_decay on the MLP kernels only."""
        t = cfg.train
        opt = optimizers.FusedAdam(
            learning_rate=optimizers.lr_schedule(t.lrate, cfg), beta_1=0.9,
            beta_2=0.99, epsilon=1e-15, weight_decay=t.weight_decay or None)
        return optimizers.loss_scaled(cfg, optimizers.kernels_only(opt, variables))

    def fixed_precision(self, cfg: Config) -> Optional[Tuple[str, str]]:
        """float32: bfloat16 products (the fused MLP op, --precision=mixed_bfloat16, where
        the CPU has AVX512-BF16) were measured 2-8% faster a step but not at equal
        quality (embedded scene, 3 minutes: -0.41 dB; lego_100, 5 minutes: +0.12;
        docs/precision.md)."""
        return "float32", ("the hash field: bfloat16 (its fused MLP op) is not measured to "
                           "keep the quality at equal time")

    def hooks(self, trainer) -> List[hooks.Hook]:
        return super().hooks(trainer) + self.field_hooks(trainer)

    def field_hooks(self, trainer) -> List[hooks.Hook]:
        """The hash field's own: its levels' release (--hash_release_steps), its XLA shapes
        logged where its query runs under XLA."""
        out = [hooks.LevelRelease(f) for f in (trainer.coarse, trainer.fine)
               if getattr(f, "level_weights", None) is not None]
        if getattr(trainer.coarse, "uses_xla", False):
            out.append(hooks.XlaShapes(bucket_of, trainer.log, trainer.xla_shapes))
        return out


register(CheaperHash())
