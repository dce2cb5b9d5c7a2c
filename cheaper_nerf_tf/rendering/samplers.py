"""The sampler protocol: where a ray batch's samples go, pass by pass (nerfacc's
estimators, nerfstudio's samplers), and the two samplers of NeRF itself.

    sampler.passes                          1, or 2 for coarse-to-fine
    sampler.sample(rays, pool=k, jitter=, training=)       -> samples (samples.py)
    sampler.resample(rays, samples, out, pool=k, seed=, training=)
                                            -> the next pass's samples, from this
                                            pass's StageOutput (its weights)
    sampler.loss_terms(samples, out)        {name: [R]} per-ray losses the sampler's own
                                            parameters learn from (the interlevel loss)
    sampler.update(step, density_fn)        what it refreshes after a train step
    sampler.trainable_variables, sampler.networks(), sampler.checkpoint_objects()
                                            what it trains and what a checkpoint holds

A sampler never runs the field: it places samples (possibly asking its own networks,
as the proposal rounds do, or its grid), and the pass (pipeline.py) evaluates them.
Implementations: StratifiedSampler and HierarchicalSampler here, GridSampler and
MarchingSampler (estimators.py: the occupancy grid), ProposalSampler (proposal.py).
"""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.rendering import compositing, sampling
from cheaper_nerf_tf.rendering.occupancy import DensityFn
from cheaper_nerf_tf.rendering.outputs import StageOutput
from cheaper_nerf_tf.rendering.samples import Intervals, RayBatch


class Sampler:
    """The protocol, with the defaults of a sampler that learns and refreshes nothing."""

    passes = 1
    # density queries spent on refreshes in this process; the grid's occupied fraction
    queried_points = 0
    occupied_fraction: Optional[float] = None

    def sample(self, rays: RayBatch, *, pool: int, jitter: Optional[tf.Tensor] = None,
               training: bool = False):
        """The first pass's samples of rays, for a field that pools `pool` of them; jitter:
        a stateless seed for stratified jitter (None: deterministic); training: the
        samples of a train step (point budgets and annealing apply)."""
        raise NotImplementedError

    def resample(self, rays: RayBatch, samples, out: StageOutput, *, pool: int,
                 seed: Optional[tf.Tensor] = None, training: bool = False):
        """The next pass's samples from this pass's samples and output."""
        raise ValueError(f"{type(self).__name__} has one pass")

    def loss_terms(self, samples, out: StageOutput) -> Dict[str, tf.Tensor]:
        """Per-ray losses [R] of a training pass that the sampler's own variables learn
        from, by name (the method weights them: Method.losses)."""
        return {}

    def update(self, step: int, density_fn: DensityFn) -> bool:
        """After train step `step`: refresh what the sampler keeps; whether it did."""
        return False

    def catch_up(self, step: int, density_fn: DensityFn) -> None:
        """After a restore at `step`: make an update a stopped run missed."""

    def restored(self) -> None:
        """Its state came from a checkpoint: drop what it cached."""

    @property
    def trainable_variables(self) -> List[tf.Variable]:
        return [v for _, net in self.networks() for v in net.trainable_variables]

    def networks(self) -> List[Tuple[str, object]]:
        """(name, network) of the networks it owns, saved beside the fields' weights."""
        return []

    def checkpoint_objects(self) -> Dict[str, object]:
        """Other trackable state by checkpoint name (the grid)."""
        return {}


class StratifiedSampler(Sampler):
    """n_samples per ray, one per bin of an even partition of [near, far] (in depth, or
    in disparity with lindisp), jittered inside its bin in training."""

    def __init__(self, n_samples: int, *, lindisp: bool = False):
        self.n_samples, self.lindisp = int(n_samples), bool(lindisp)

    def sample(self, rays: RayBatch, *, pool: int, jitter: Optional[tf.Tensor] = None,
               training: bool = False) -> Intervals:
        z = sampling.stratified_samples(rays.near, rays.far, self.n_samples,
                                        lindisp=self.lindisp, seed=jitter)
        return intervals_at(z, rays, pool)


def intervals_at(z: tf.Tensor, rays: RayBatch, pool: int) -> Intervals:
    """Intervals of samples z [R, S]: each runs to the next sample, the last to far."""
    return Intervals(z, compositing.compute_deltas(z, rays.directions, rays.far), pool)


class HierarchicalSampler(StratifiedSampler):
    """NeRF's coarse-to-fine: the stratified samples, then n_importance more drawn from
    the coarse pass's weights (inverse CDF), merged with the coarse ones in order."""

    passes = 2

    def __init__(self, n_samples: int, n_importance: int, *, lindisp: bool = False):
        super().__init__(n_samples, lindisp=lindisp)
        self.n_importance = int(n_importance)

    def resample(self, rays: RayBatch, samples: Intervals, out: StageOutput, *, pool: int,
                 seed: Optional[tf.Tensor] = None, training: bool = False) -> Intervals:
        """samples: the coarse pass's Intervals; out: its output (pooled z and weights)."""
        extra = sampling.sample_pdf(midpoint_bins(out.z_vals, rays.near, rays.far),
                                    out.weights, self.n_importance, seed=seed)
        return intervals_at(tf.sort(tf.concat([samples.z, extra], -1), axis=-1), rays, pool)


def midpoint_bins(z: tf.Tensor, near: tf.Tensor, far: tf.Tensor) -> tf.Tensor:
    """Bin edges [R, P + 1] around samples z [R, P]: near, the midpoints, far.

    Unlike the reference (bins between midpoints only, dropping the first and last
    weights) every coarse weight gets a bin, which also works for one coarse sample.
    """
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    return tf.concat([near[:, None], mids, far[:, None]], -1)


def from_config(cfg) -> Sampler:
    """NeRF's sampler of a RenderConfig: stratified, hierarchical with --n_importance."""
    if cfg.n_importance > 0:
        return HierarchicalSampler(cfg.n_samples, cfg.n_importance, lindisp=cfg.lindisp)
    return StratifiedSampler(cfg.n_samples, lindisp=cfg.lindisp)
