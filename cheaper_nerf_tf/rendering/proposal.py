"""The proposal estimator of mip-NeRF 360 (Barron et al., CVPR 2022) and nerfacto: small
density fields sample each ray in rounds, so that the field's own samples fall where
its weight is instead of where an occupancy grid is merely occupied.

    edges_0     = even(near, far, n_0)                 [R, n_0 + 1] interval edges
    w_k         = weights of proposal k's density over edges_k's intervals
    edges_k+1   = resample(edges_k, w_k ** a, n_k+1)   inverse CDF of the histogram
    the field runs on the last round's intervals (n_samples of them)

A proposal network learns from the interlevel loss alone (mip-NeRF 360, eq. 13): its
histogram must bound the field's from above,

    L = sum_i max(0, w_i - W_i)^2 / (w_i + eps),  W_i = the proposal weight of every
        proposal interval that overlaps the field's interval i (outer_weights)

with the field's intervals and weights held constant (stop_gradient): the field is
trained by the photometric loss only. Early in a run the proposal histograms are
flattened by an exponent a that grows from 0 to 1 over anneal_steps (nerfacto's
schedule, slope 10), and each resampling spreads a `padding` share of its samples
evenly over the ray, so no stretch of a ray goes unsampled for good.

All of it is dense [R, n] tensors (every ray has the same counts), pure functions but
for ProposalSampler, which holds the networks and their rounds and is the run's sampler
(samplers.py): its samples are Intervals with their edges, its loss term the
interlevel loss.
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.rendering import compositing, sampling
from cheaper_nerf_tf.rendering.samplers import Sampler
from cheaper_nerf_tf.rendering.samples import Intervals, RayBatch

ANNEAL_SLOPE = 10.0  # nerfacto's
EPS = float(np.finfo(np.float32).eps)


def even_edges(near: tf.Tensor, far: tf.Tensor, n: int,
               seed: Optional[tf.Tensor] = None) -> tf.Tensor:
    """n intervals across [near, far] [R]: edges [R, n + 1], from near to far; with a
    seed every inner edge is jittered within half an interval (still sorted)."""
    t = tf.range(n + 1, dtype=tf.float32) / n
    r = tf.shape(near)[0]
    t = tf.broadcast_to(t[None], [r, n + 1])
    if seed is not None and n > 1:
        u = tf.random.stateless_uniform([r, n - 1], seed=seed) - 0.5
        t = tf.concat([t[:, :1], t[:, 1:-1] + u / n, t[:, -1:]], -1)
    return near[:, None] + (far - near)[:, None] * t


def resample_edges(edges: tf.Tensor, weights: tf.Tensor, n: int, *, padding: float,
                   seed: Optional[tf.Tensor] = None) -> tf.Tensor:
    """n new intervals from the histogram weights [R, B] over edges [R, B + 1].

    The density sampled is (1 - padding) w / sum(w) + padding / B per bin (uniform
    where w sums to 0 or is not finite); its inverse CDF is read at n + 1 quantiles
    (i + 1/2) / (n + 1), or (i + U_i) / (n + 1) with a seed, so the edges are sorted and
    lie inside [edges[:, 0], edges[:, -1]]. Gradients are stopped.
    Returns [R, n + 1].
    """
    edges = tf.stop_gradient(tf.cast(edges, tf.float32))
    pdf, uniform = sampling.normalised(weights)
    pdf = (1.0 - padding) * pdf + padding * uniform
    r = tf.shape(edges)[0]
    offset = (tf.fill([r, n + 1], 0.5) if seed is None
              else tf.random.stateless_uniform([r, n + 1], seed=seed))
    u = (tf.range(n + 1, dtype=tf.float32)[None] + offset) / (n + 1)
    # the quantiles rise, so the edges do; the running max only irons out round-off
    return tf.stop_gradient(_cummax(sampling.inverse_cdf(edges, pdf, u)))


def _cummax(x: tf.Tensor) -> tf.Tensor:
    """The running maximum along the last axis of [R, n] (log2 n doubling steps)."""
    n, shift = x.shape[-1], 1
    while n is not None and shift < n:
        x = tf.maximum(x, tf.pad(x[:, :-shift], [[0, 0], [shift, 0]],
                                 constant_values=float("-inf")))
        shift *= 2
    return x


def outer_weights(t: tf.Tensor, t_env: tf.Tensor, w_env: tf.Tensor) -> tf.Tensor:
    """The envelope's weight over each interval of t: for interval [t_i, t_i+1] the sum of
    w_env over the envelope intervals [t_env_j, t_env_j+1] with t_env_j+1 > t_i and
    t_env_j <= t_i+1 (mip-NeRF 360's inner_outer, the outer measure).

    Args: t [R, N + 1] and t_env [R, M + 1] sorted edges; w_env [R, M].
    Returns: [R, N], differentiable in w_env.
    """
    m = tf.shape(w_env)[-1]
    cw = tf.concat([tf.zeros_like(w_env[:, :1]), tf.math.cumsum(w_env, -1)], -1)
    t, t_env = tf.cast(t, t_env.dtype), tf.stop_gradient(t_env)
    after = tf.searchsorted(t_env, t, side="right")  # edges of t_env at or below each t
    hi = tf.minimum(after[:, 1:], m)
    lo = tf.maximum(after[:, :-1] - 1, 0)
    return tf.gather(cw, hi, batch_dims=1) - tf.gather(cw, lo, batch_dims=1)


def interlevel_loss(t: tf.Tensor, w: tf.Tensor,
                    rounds: Sequence[Tuple[tf.Tensor, tf.Tensor]]) -> tf.Tensor:
    """Each ray's interlevel loss (the module docstring), summed over the rounds.

    Args: t [R, N + 1], w [R, N]: the field's intervals and weights (held constant);
      rounds: (edges [R, M + 1], weights [R, M]) of each proposal round.
    Returns: [R] float32.
    """
    t, w = tf.stop_gradient(tf.cast(t, tf.float32)), tf.stop_gradient(tf.cast(w, tf.float32))
    total = tf.zeros_like(w[:, 0])
    for t_env, w_env in rounds:
        outer = outer_weights(t, tf.cast(t_env, tf.float32), tf.cast(w_env, tf.float32))
        total += tf.reduce_sum(tf.square(tf.maximum(w - outer, 0.0)) / (w + EPS), -1)
    return total


def anneal(step, steps: int) -> tf.Tensor:
    """The histograms' exponent at a step: nerfacto's bias(f, 10) = 10 f / (9 f + 1) of
    f = min(step / steps, 1) (1 from the start where steps is 0)."""
    if steps <= 0:
        return tf.constant(1.0)
    f = tf.clip_by_value(tf.cast(step, tf.float32) / steps, 0.0, 1.0)
    return ANNEAL_SLOPE * f / ((ANNEAL_SLOPE - 1.0) * f + 1.0)


SPACINGS = ("linear", "piecewise")


class Spacing:
    """Where a proposal sampler's edges live along a ray, and how they map to t.

    linear: the edges are t itself, even in [near, far] (bounded scenes, NDC).
    piecewise: nerfacto's spacing for unbounded scenes, s in [0, 1] even, through
      g(t) = t / 2 below t = 1 (the cameras' cube of a normalised capture) and
      1 - 1 / (2 t) beyond (linear in disparity), s = (g(t) - g(near)) / (g(far) -
      g(near)): half the even samples near the cameras, half out to far. The
      histograms, their resampling, the interlevel and the distortion loss then all
      work in s (mip-NeRF 360's normalised distance), the field at the t of each s.
    """

    def __init__(self, kind: str = "linear"):
        if kind not in SPACINGS:
            raise ValueError(f"spacing {kind!r} is not one of {SPACINGS}")
        self.kind = kind

    def span(self, near: tf.Tensor, far: tf.Tensor) -> Tuple[tf.Tensor, tf.Tensor]:
        """The ends [R] of each ray's edges."""
        if self.kind == "linear":
            return near, far
        return tf.zeros_like(near), tf.ones_like(far)

    def to_t(self, s: tf.Tensor, near: tf.Tensor, far: tf.Tensor) -> tf.Tensor:
        """The ray parameter t [R, n] of edges s [R, n] of rays with bounds [R]."""
        if self.kind == "linear":
            return s
        g0, g1 = _g(near)[:, None], _g(far)[:, None]
        y = g0 + s * (g1 - g0)
        return tf.where(y < 0.5, 2.0 * y, 1.0 / (2.0 - 2.0 * tf.minimum(y, 1.0 - EPS)))


def _g(t: tf.Tensor) -> tf.Tensor:
    return tf.where(t < 1.0, 0.5 * t, 1.0 - 0.5 / tf.maximum(t, 1.0))


def piecewise_s(t, near, far) -> tf.Tensor:
    """The piecewise spacing's s in [0, 1] of ray parameters t between near and far
    (Spacing's g, normalised; the inverse of Spacing("piecewise").to_t), float64."""
    t, near, far = (tf.constant(v, tf.float64) for v in (t, near, far))
    g0, g1 = _g(near), _g(far)
    return (_g(t) - g0) / tf.maximum(g1 - g0, 1e-6)


def intervals(origins: tf.Tensor, directions: tf.Tensor, edges: tf.Tensor):
    """The intervals between edges [R, n + 1] of rays [R]: their midpoints [R, n], the
    points there [R, n, 3] and their lengths in world units [R, n]."""
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    points = origins[:, None, :] + directions[:, None, :] * mids[..., None]
    deltas = (edges[:, 1:] - edges[:, :-1]) * tf.norm(directions, axis=-1, keepdims=True)
    return mids, points, deltas


class Proposals(NamedTuple):
    """edges [R, n + 1]: the intervals the field runs on; rounds: (edges, weights) of
    each proposal round, for the interlevel loss."""

    edges: tf.Tensor
    rounds: Tuple[Tuple[tf.Tensor, tf.Tensor], ...]


class ProposalSampler(Sampler):
    """A run's proposal networks and their rounds, as a sampler (samplers.py): the
    field's n_samples intervals a ray, with the interlevel loss as its own loss term.

    Args:
      nets: one density network (fields/proposal_field.py) per round.
      samples: each round's samples per ray (len(nets) of them).
      n_samples: the field's intervals a ray (the last round's output).
      padding: resample_edges's share of even samples.
      anneal_steps: the annealing's length (0: none); step: the run's step variable,
        which the training rounds read it from.
      spacing: Spacing's kind ("linear", "piecewise").
      near_scaling: the field's gradients scaled near the cameras (samples.Intervals),
        within near_reach of them.
    """

    def __init__(self, nets: Sequence, samples: Sequence[int], *, n_samples: int,
                 padding: float, anneal_steps: int, step: Optional[tf.Variable] = None,
                 spacing: str = "linear", near_scaling: bool = False,
                 near_reach: float = 1.0):
        if len(nets) != len(samples):
            raise ValueError(f"{len(nets)} proposal networks for {len(samples)} rounds")
        self.nets, self.samples = list(nets), [int(n) for n in samples]
        self.n_samples = int(n_samples)
        self.padding, self.anneal_steps, self.step = float(padding), int(anneal_steps), step
        self.spacing = Spacing(spacing)
        self.near_scaling, self.near_reach = bool(near_scaling), float(near_reach)

    def networks(self) -> List[Tuple[str, object]]:
        return [(f"proposal_{i}", net) for i, net in enumerate(self.nets)]

    def sample(self, rays: RayBatch, *, pool: int, jitter: Optional[tf.Tensor] = None,
               training: bool = False) -> Intervals:
        """The field's n_samples intervals (their midpoints, pooled by `pool` in the
        pass: k intervals a point, their deltas summed), with the rounds' histograms."""
        props = self.propose(rays.origins, rays.directions, rays.near, rays.far,
                             self.n_samples, training=training, seed=jitter)
        t = self.spacing.to_t(props.edges, rays.near, rays.far)
        mids, _, deltas = intervals(rays.origins, rays.directions, t)
        return Intervals(mids, deltas, pool, edges=props.edges, rounds=props.rounds,
                         near_scaling=self.near_scaling and training,
                         near_reach=self.near_reach)

    def loss_terms(self, samples: Intervals, out) -> Dict[str, tf.Tensor]:
        """Each ray's interlevel loss [R]: the pooled intervals' weights against every
        round's histogram."""
        return {"interlevel": interlevel_loss(samples.edges[:, ::samples.pool], out.weights,
                                              samples.rounds)}

    def propose(self, origins: tf.Tensor, directions: tf.Tensor, near: tf.Tensor,
                far: tf.Tensor, n: int, *, training: bool = False,
                seed: Optional[tf.Tensor] = None) -> Proposals:
        """The field's n intervals for rays [R] in [near, far] [R]: every round's
        network at its intervals' midpoints, each histogram resampled into the next.
        training: the histograms annealed by the run's step; seed: every round jittered
        (None: deterministic, as in evaluation or with --noperturb). The edges, the
        rounds' included, are in the spacing's s (t itself for linear)."""
        seeds = ([None] * (len(self.nets) + 1) if seed is None else tf.unstack(
            tf.random.experimental.stateless_split(seed, len(self.nets) + 1)))
        power = (anneal(self.step, self.anneal_steps) if training and self.step is not None
                 else tf.constant(1.0))
        lo, hi = self.spacing.span(near, far)
        edges = even_edges(lo, hi, self.samples[0], seeds[0])
        rounds = []
        for i, net in enumerate(self.nets):
            mids, points, deltas = intervals(origins, directions,
                                             self.spacing.to_t(edges, near, far))
            sigma = tf.reshape(net(tf.reshape(points, [-1, 3])), tf.shape(mids))
            weights = compositing.compute_weights(sigma, deltas)[0]
            rounds.append((edges, weights))
            count = self.samples[i + 1] if i + 1 < len(self.nets) else n
            edges = resample_edges(edges, tf.pow(tf.stop_gradient(weights), power), count,
                                   padding=self.padding, seed=seeds[i + 1])
        return Proposals(edges, tuple(rounds))
