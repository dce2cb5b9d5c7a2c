"""Packed samples that follow the occupancy grid (cheaper_occ with --render_step > 0).

Rays are marched at a fixed step in world units over their chord through the scene box,
and only the samples whose point lies in an occupied cell are kept, so the work per ray
grows with the occupied length it crosses, not with a sample count. Samples travel
packed, as nerfacc keeps them: flat [K] arrays with a sorted ray index, each ray's
samples contiguous and in order, never padded to the longest ray.

Pooling (Cheaper-NeRF's embedding) then averages k consecutive kept samples of one ray
into one MLP point and sums their intervals. A group never spans an empty gap: after a
run of occupied samples ends (a pruned sample, or the ray's end), the next kept sample
starts a new group. Averaging across a gap would put the MLP point in empty space
between two pieces of matter, where the point stands for neither; the price is an
occasional group of fewer than k samples at the end of each run.

    march(...) -> Packed (kept samples) -> pool(..., k) -> Packed (MLP points)
    -> field at the points (in segments, with early stopping) -> render.render_packed
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import tensorflow as tf

from cheaper_nerf_tf import native


@dataclasses.dataclass
class Packed:
    """Samples of num_rays rays, packed.

    ray_ids [K] int32 (sorted), t_starts, t_ends [K] (the interval of each sample in ray
    parameters: deltas are (t_ends - t_starts) |d|), t_points [K] (where the point sits,
    inside its interval), points [K, 3], order [K] float32 (where along its ray the
    sample lies, as a fraction of the ray's candidate count, in [0, 1): for marching in
    segments), candidate [K] int32 (the sample's position among its ray's candidates: a
    jump marks an empty gap).
    """

    ray_ids: tf.Tensor
    t_starts: tf.Tensor
    t_ends: tf.Tensor
    t_points: tf.Tensor
    points: tf.Tensor
    order: tf.Tensor
    candidate: tf.Tensor
    num_rays: tf.Tensor

    @property
    def size(self) -> tf.Tensor:
        return tf.shape(self.ray_ids)[0]


def march(origins: tf.Tensor, directions: tf.Tensor, near: tf.Tensor, far: tf.Tensor,
          grid, step: float, max_per_ray: int, *, seed: Optional[tf.Tensor] = None,
          kernel: str = "auto") -> Packed:
    """Samples every `step` world units along each ray, kept where the grid is occupied.

    Ray r's interval [near_r, far_r] is cut into n_r = ceil(length / dt_r) pieces of
    parameter length dt_r = step / |d_r| (the last one ends at far_r; at most
    max_per_ray pieces, beyond which a ray's tail is dropped). A piece's point sits at
    its middle, or at a uniform random place inside it when seed is given (stratified
    jitter, for training). A ray whose origin, direction, near or far is not finite gets
    no samples.

    Args:
      origins, directions: [R, 3]; near, far: [R] (clipped to the grid's box).
      grid: an OccupancyGrid (query(points [N, 3]) -> bool [N]).
      kernel: "native" (the C++ op, cheaper_nerf_tf/native: it walks the grid's cells and
        tries only the candidates near occupied ones; its jitter is a hash of (seed, ray,
        candidate), not TF's random numbers), "tf" (below: the reference), or "auto"
        (native where available).
    Returns:
      the kept samples, packed.
    """
    if native.resolve(kernel) == "native":
        return march_pooled(origins, directions, near, far, grid, step, max_per_ray, 1, 0,
                            seed=seed, kernel=kernel)[0]
    o, d = tf.cast(origins, tf.float32), tf.cast(directions, tf.float32)
    num_rays = tf.shape(o)[0]
    dt, n = _candidates(o, d, near, far, step, max_per_ray)
    ray_ids = tf.repeat(tf.range(num_rays, dtype=tf.int32), n)  # [N] candidates
    first = tf.math.cumsum(n, exclusive=True)
    i = tf.range(tf.shape(ray_ids)[0], dtype=tf.int32) - tf.gather(first, ray_ids)
    fi = tf.cast(i, tf.float32)
    near_c, far_c, dt_c = (tf.gather(x, ray_ids) for x in (near, far, dt))
    t0 = near_c + fi * dt_c
    t1 = tf.minimum(t0 + dt_c, far_c)
    u = (0.5 if seed is None else
         tf.random.stateless_uniform(tf.shape(t0), seed=seed, dtype=tf.float32))
    tp = t0 + (t1 - t0) * u
    pts = tf.gather(o, ray_ids) + tf.gather(d, ray_ids) * tp[:, None]
    keep = grid.query(pts) & (t1 > t0)
    order = fi / tf.cast(tf.maximum(tf.gather(n, ray_ids), 1), tf.float32)
    idx = tf.where(keep)[:, 0]
    return Packed(ray_ids=tf.gather(ray_ids, idx), t_starts=tf.gather(t0, idx),
                  t_ends=tf.gather(t1, idx), t_points=tf.gather(tp, idx),
                  points=tf.gather(pts, idx), order=tf.gather(order, idx),
                  candidate=tf.gather(i, idx), num_rays=num_rays)


def _candidates(o: tf.Tensor, d: tf.Tensor, near: tf.Tensor, far: tf.Tensor, step: float,
                max_per_ray: int):
    """Each ray's parameter step dt [R] and candidate count n [R] int32 (march()): none
    for a ray with a non-finite origin, direction or bound."""
    finite = (tf.reduce_all(tf.math.is_finite(o), -1) & tf.reduce_all(tf.math.is_finite(d), -1)
              & tf.math.is_finite(near) & tf.math.is_finite(far))
    dt = step / tf.maximum(tf.norm(d, axis=-1), 1e-12)
    length = tf.where(finite, tf.maximum(far - near, 0.0), 0.0)
    # bounded as a float first: a huge length's count may not fit in an int32
    n = tf.cast(tf.minimum(tf.math.ceil(length / dt), float(max_per_ray)), tf.int32)
    return dt, tf.where((length > 0) & (dt > 0), tf.maximum(n, 1), 0)


def march_pooled(origins: tf.Tensor, directions: tf.Tensor, near: tf.Tensor, far: tf.Tensor,
                 grid, step: float, max_per_ray: int, k: int, budget, *,
                 seed: Optional[tf.Tensor] = None, kernel: str = "auto"):
    """march() then pool() by the factor k, or by k m where budget > 0 points would be
    exceeded: m = max(1, ceil(K / (k budget))) for the K kept samples.

    Args (besides march's): k: the field's pool factor (a Python int); budget: the most
      pooled points wanted (an int32 scalar; 0: no bound).
    Returns:
      (the pooled samples (Packed), K [] int32, the factor used [] int32). The native
      kernel pools as it marches, so the K unpooled samples are never written (for fern
      at full size, 34 M samples a view for 3.4 M points).
    """
    if native.resolve(kernel) == "native":
        o, d = tf.cast(origins, tf.float32), tf.cast(directions, tf.float32)
        dt, n = _candidates(o, d, near, far, step, max_per_ray)
        *fields, size, factor = native.march(o, d, near, far, dt, n, grid.occupied,
                                             grid.lower, grid.upper, grid.cell_size,
                                             grid.resolution, seed, k, budget)
        return Packed(*fields, num_rays=tf.shape(o)[0]), size, factor
    samples = march(origins, directions, near, far, grid, step, max_per_ray, seed=seed,
                    kernel="tf")
    factor = tf.constant(k, tf.int32)
    if not isinstance(budget, int) or budget > 0:
        factor = k * tf.maximum(1, -(-samples.size // (k * budget)))  # k * ceil(.)
    return pool(samples, factor), samples.size, factor


def pool(samples: Packed, k) -> Packed:
    """Cheaper-NeRF pooling of packed samples: k consecutive samples of one ray, never
    across an empty gap, become one point at their mean (see the module docstring).

    The pooled sample's interval is [first start, last end] of its members, whose
    lengths are summed (members are adjacent, so this is their union); t_points is the
    members' mean parameter, so points = o + d t_points is the mean of their points.
    k: a Python int or an int32 scalar tensor.
    """
    if isinstance(k, int) and k == 1:
        return samples
    ray, cand = samples.ray_ids, samples.candidate
    count = tf.shape(ray)[0]
    new_run = ((ray != tf.concat([[-1], ray[:-1]], 0))
               | (cand != tf.concat([[-2], cand[:-1]], 0) + 1))
    pos = tf.range(count, dtype=tf.int32)
    starts = tf.cast(tf.where(new_run)[:, 0], tf.int32)  # sorted first indices of runs
    run_start = tf.gather(starts, tf.maximum(
        tf.searchsorted(starts, pos, side="right") - 1, 0))
    new_group = new_run | ((pos - run_start) % k == 0)
    group = tf.math.cumsum(tf.cast(new_group, tf.int32)) - 1  # [K] sorted group ids
    mean = lambda x: tf.math.segment_mean(x, group)  # noqa: E731
    return Packed(ray_ids=tf.math.segment_max(ray, group),
                  t_starts=tf.math.segment_min(samples.t_starts, group),
                  t_ends=tf.math.segment_max(samples.t_ends, group),
                  t_points=mean(samples.t_points), points=mean(samples.points),
                  order=tf.math.segment_min(samples.order, group),
                  candidate=tf.math.segment_min(cand, group), num_rays=samples.num_rays)


def segments_of(order: tf.Tensor, num_segments: int) -> tf.Tensor:
    """The marching segment [K] int32 of each sample from its order in [0, 1)."""
    return tf.minimum(tf.cast(tf.floor(order * num_segments), tf.int32), num_segments - 1)


def step_for(cfg, aabb) -> float:
    """The marching step in world units of a RenderConfig: its --render_step, or the box
    diagonal / 1024 (-1)."""
    step = cfg.render_step
    return step if step > 0 else auto_step(aabb)


def auto_step(aabb, divisions: int = 1024) -> float:
    """nerfacc's render step: the box diagonal / divisions."""
    lo, hi = aabb[0], aabb[1]
    return math.sqrt(sum((float(b) - float(a)) ** 2 for a, b in zip(lo, hi))) / divisions


def max_per_ray(aabb, step: float) -> int:
    """Candidates a ray inside the box can need: its longest chord (the diagonal) / step."""
    return int(math.ceil(auto_step(aabb, 1) / step)) + 1
