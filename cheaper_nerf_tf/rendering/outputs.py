"""What rendering returns: one pass's rays (StageOutput), a batch's passes (RayOutputs),
and a chunk of an image (ChunkOutput).

NamedTuples, so they cross tf.function and tf.distribute like dicts (tf.nest maps them)
while every field has one name and one meaning. Counts are per batch, summed over the
rays: a sample is a point on a ray before pooling, an MLP point is what the field
evaluates (a pooled group of samples, or a sample where nothing is pooled).
"""

from __future__ import annotations

from typing import Dict, NamedTuple, Optional

import tensorflow as tf


class StageOutput(NamedTuple):
    """One pass (coarse or fine) over R rays.

    rgb [R, 3], depth, disp, acc [R]: the composited rays.
    composited []: samples that reached compositing (the density mask drops the rest).
    mlp_points []: points the field evaluated (pruned points are not evaluated).
    live_points []: of those, the ones with sigma > 0 (0 on every step: a dead stage).
    pool []: the pool factor used (the field's, or larger where a point budget merged).
    samples []: samples before pooling (the grid's march: those in occupied cells).
    weights, z_vals [R, S/k]: the pooled samples' weights and depths, which the fine
      pass samples from; None for the grid's packed samples (no fine pass follows).
    distortion [R]: each ray's distortion loss (rendering/regularizers.py), where the
      pass was asked for it (--distortion > 0, the final pass in training); else None.
    """

    rgb: tf.Tensor
    depth: tf.Tensor
    disp: tf.Tensor
    acc: tf.Tensor
    composited: tf.Tensor
    mlp_points: tf.Tensor
    live_points: tf.Tensor
    pool: tf.Tensor
    samples: tf.Tensor
    weights: Optional[tf.Tensor] = None
    z_vals: Optional[tf.Tensor] = None
    distortion: Optional[tf.Tensor] = None


class RayOutputs(NamedTuple):
    """A ray batch's passes: coarse, and fine where the run has a fine pass; terms: the
    sampler's per-ray loss terms [R] by name, in training (the proposal rounds'
    interlevel loss), else empty."""

    coarse: StageOutput
    fine: Optional[StageOutput] = None
    terms: Optional[Dict[str, tf.Tensor]] = None

    @property
    def final(self) -> StageOutput:
        """The pass that counts: fine where there is one, else coarse."""
        return self.coarse if self.fine is None else self.fine

    def stages(self) -> Dict[str, StageOutput]:
        """{stage name: output} of the passes that ran, coarse first."""
        return {name: out for name, out in (("coarse", self.coarse), ("fine", self.fine))
                if out is not None}

    def total(self, field: str) -> tf.Tensor:
        """A count summed over the passes, as int64 (e.g. total('mlp_points'))."""
        return tf.add_n([tf.cast(getattr(o, field), tf.int64) for o in self.stages().values()])


class ChunkOutput(NamedTuple):
    """A chunk of C rays of an image, rendered by the pass that counts.

    rgb [C, 3], depth, disp, acc [C]; mlp_points [] and composited [] summed over the
    passes (StageOutput's meanings).
    """

    rgb: tf.Tensor
    depth: tf.Tensor
    disp: tf.Tensor
    acc: tf.Tensor
    mlp_points: tf.Tensor
    composited: tf.Tensor
