"""nerfacc's estimator interface over the occupancy grid: which samples of a ray batch
reach the field (sampling), and when the grid learns from the field (update).

    est = OccupancyEstimator(grid, density_fn, warmup=..., every=..., fraction=..., seed=...)
    est.sampling(field, points, z_vals, deltas, viewdirs, ...) -> Pruned
    est.march(origins, directions, near, far, step, ...)      (samples along the grid)
    est.update(step) -> bool                                   (a refresh when due)

Pruning runs the field only on kept samples (tf.boolean_mask before the MLP), in pieces
along the rays when early stopping is on (query_in_segments, which the grid-following
path of pipeline.py shares); pruned samples get sigma = 0, which the masked compositing
drops exactly. The grid itself (its cells, bits and refresh) is occupancy.py's.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, NamedTuple, Optional

import tensorflow as tf

from cheaper_nerf_tf.fields.base import Field
from cheaper_nerf_tf.rendering import compositing, marching
from cheaper_nerf_tf.rendering.occupancy import DensityFn, OccupancyGrid


def query_in_segments(field: Field, points: tf.Tensor, views: tf.Tensor, ray_ids: tf.Tensor,
                       deltas: tf.Tensor, segment: tf.Tensor, num_rays, *, segments: int,
                       early_stop: float, noise_std: float,
                       noise_seed: Optional[tf.Tensor]):
    """The field at flat points, piece by piece along the rays, with early stopping.

    Args:
      points: [N, 3] points to evaluate; views: [N, 3]; ray_ids: [N] their rays (in
        [0, num_rays)); deltas: [N] their intervals; segment: [N] int32 in [0, segments):
        the piece of its ray a point belongs to.
      early_stop: transmittance below which a ray's points in later pieces are not
        evaluated (0: off); the transmittance is accumulated without gradient (it only
        selects points).
    Returns:
      rgb [N, 3], sigma [N] (zeros where not evaluated), count [] (field evaluations).
    """
    seeds = ([None] * segments if noise_seed is None else
             tf.unstack(tf.random.experimental.stateless_split(noise_seed, segments)))
    if segments == 1:
        # one piece holds every point in order: no selection, and no scatter back (the
        # pair cost 1.2 ms of a 27-ms lego_100 cheaper_hash step for an identity)
        noise = ({} if noise_std <= 0 or seeds[0] is None else
                 {"noise_std": noise_std, "noise_seed": seeds[0]})
        rgb, sigma = field.query(points, views, **noise)
        return tf.cast(rgb, tf.float32), tf.cast(sigma, tf.float32), tf.shape(points)[0]
    tau_max = -math.log(early_stop) if early_stop > 0 else None
    tau = tf.zeros([num_rays])
    idxs, rgbs, sigmas = [], [], []
    for g in range(segments):
        sel = segment == g
        if tau_max is not None and g > 0:
            sel &= tf.gather(tau < tau_max, ray_ids)
        idx = tf.where(sel)[:, 0]
        noise = ({} if noise_std <= 0 or seeds[g] is None else
                 {"noise_std": noise_std, "noise_seed": seeds[g]})
        rgb_k, sig_k = field.query(tf.gather(points, idx), tf.gather(views, idx), **noise)
        idxs.append(idx)
        rgbs.append(tf.cast(rgb_k, tf.float32))
        sigmas.append(tf.cast(sig_k, tf.float32))
        if tau_max is not None:
            tau += tf.stop_gradient(tf.math.unsorted_segment_sum(
                compositing.optical_depth(sigmas[-1], tf.gather(deltas, idx)),
                tf.gather(ray_ids, idx), num_rays))
    where = tf.concat(idxs, 0)[:, None]
    n = tf.shape(ray_ids, out_type=tf.int64)
    sigma = tf.scatter_nd(where, tf.concat(sigmas, 0), n)
    rgb = tf.scatter_nd(where, tf.concat(rgbs, 0), tf.concat([n, [3]], 0))
    return rgb, sigma, tf.shape(where)[0]


class Pruned(NamedTuple):
    """The field's outputs at a stage's pooled samples after pruning.

    rgb [R, P, 3] and sigma [R, P] (zeros where pruned or merged away); z_vals and deltas
    [R, P] (a merged group's mean z in all its columns, its summed delta in its first);
    evaluated [] the field evaluations; merge [] int32 the columns merged per group (1:
    plain pruning).
    """

    rgb: tf.Tensor
    sigma: tf.Tensor
    z_vals: tf.Tensor
    deltas: tf.Tensor
    evaluated: tf.Tensor
    merge: tf.Tensor


def kept_samples(grid: OccupancyGrid, points: tf.Tensor, deltas: tf.Tensor,
          segments: int, early_stop: float):
    """The pooled samples the grid keeps, and where a ray's pieces begin.

    Returns idx [K, 2] int64 (ray, column) in row-major order, edges [pieces - 1] int64
    (the first column of each later piece), pieces (1 without early stopping)."""
    p = points.shape[1]
    idx = tf.where(grid.query(points) & (deltas > 0))
    pieces = max(1, min(segments if early_stop > 0 else 1, p))
    edges = tf.constant([round(i * p / pieces) for i in range(1, pieces)], tf.int64)
    return idx, edges, pieces


def prune(field: Field, grid: OccupancyGrid, points: tf.Tensor,
           z_vals: tf.Tensor, deltas: tf.Tensor, viewdirs: tf.Tensor, *,
           early_stop: float, segments: int, noise_std: float,
           noise_seed: Optional[tf.Tensor]) -> Pruned:
    """Run the field only where the grid is occupied (and the ray is not yet opaque).

    Args:
      points: [R, P, 3] pooled sample points; z_vals, deltas: [R, P]; viewdirs: [R, 3].
      early_stop, segments: as query_in_segments, the pieces being equal column ranges.
    """
    r, p = tf.shape(points)[0], points.shape[1]
    idx, edges, pieces = kept_samples(grid, points, deltas, segments, early_stop)
    segment = tf.cast(tf.searchsorted(edges, idx[:, 1], side="right"), tf.int32)
    rgb_k, sig_k, evaluated = query_in_segments(
        field, tf.gather_nd(points, idx), tf.gather(viewdirs, idx[:, 0]), idx[:, 0],
        tf.gather_nd(deltas, idx), segment, r, segments=pieces, early_stop=early_stop,
        noise_std=noise_std, noise_seed=noise_seed)
    shape = tf.stack([tf.cast(r, tf.int64), p])
    return Pruned(tf.scatter_nd(idx, rgb_k, tf.concat([shape, [3]], 0)),
                  tf.scatter_nd(idx, sig_k, shape), z_vals, deltas, evaluated,
                  tf.constant(1, tf.int32))


def prune_merged(field: Field, grid: OccupancyGrid, points: tf.Tensor,
                  z_vals: tf.Tensor, deltas: tf.Tensor, viewdirs: tf.Tensor, *,
                  early_stop: float, segments: int, noise_std: float,
                  noise_seed: Optional[tf.Tensor], points_per_ray: int) -> Pruned:
    """prune with the warm-up's point bound (points_per_ray > 0).

    Before the grid's first refresh nothing is pruned yet: if the K kept points exceed
    R * points_per_ray, each ray's kept points are merged in groups of m consecutive
    columns, m = ceil(K / (R * points_per_ray)): a group is the mean of its kept points,
    its z the mean z and its delta the sum of theirs (pruned columns inside a group are
    left out). A group's result goes to its first column and its z to all of its
    columns; the others keep sigma = 0, which composites as if absent. With m = 1 (and
    always once the grid has been refreshed) this is prune, exactly.
    """
    r, p = tf.shape(points)[0], points.shape[1]
    idx, edges, pieces = kept_samples(grid, points, deltas, segments, early_stop)
    shape = tf.stack([tf.cast(r, tf.int64), p])
    budget = tf.cast(tf.maximum(r * points_per_ray, 1), tf.int64)
    kept = tf.shape(idx, out_type=tf.int64)[0]
    m = tf.minimum(tf.maximum(tf.constant(1, tf.int64), -(-kept // budget)), p)
    # a refreshed grid prunes: from then on the MLP sees Cheaper-NeRF's own points
    # (bounding them for good keeps the density smeared and the grid full)
    m = tf.where(grid.refreshes > 0, tf.constant(1, tf.int64), m)
    groups = -(-p // m)  # per ray
    group, slot = tf.unique(idx[:, 0] * groups + idx[:, 1] // m)  # in row-major order
    n = tf.shape(group)[0]
    count = tf.math.unsorted_segment_sum(tf.ones_like(slot, tf.float32), slot, n)
    by_group = tf.stack([group // groups, group % groups], -1)  # [G, 2] (ray, group)
    where = by_group * tf.stack([tf.constant(1, tf.int64), m])  # (ray, first column)
    g_points = tf.math.unsorted_segment_sum(tf.gather_nd(points, idx), slot, n) / count[:, None]
    g_z = tf.math.unsorted_segment_sum(tf.gather_nd(z_vals, idx), slot, n) / count
    g_deltas = tf.math.unsorted_segment_sum(tf.gather_nd(deltas, idx), slot, n)
    segment = tf.cast(tf.searchsorted(edges, where[:, 1], side="right"), tf.int32)
    rgb_k, sig_k, evaluated = query_in_segments(
        field, g_points, tf.gather(viewdirs, where[:, 0]), where[:, 0], g_deltas, segment, r,
        segments=pieces, early_stop=early_stop, noise_std=noise_std, noise_seed=noise_seed)
    heads = tf.scatter_nd(where, tf.ones_like(g_z, tf.bool), shape)  # a group's first column
    # every column of a kept group takes its mean z, so z stays sorted along the ray
    g_shape = tf.stack([tf.cast(r, tf.int64), groups])
    col_group = tf.range(p, dtype=tf.int64) // m
    in_group = tf.gather(tf.scatter_nd(by_group, tf.ones_like(g_z, tf.bool), g_shape),
                         col_group, axis=1)
    z_out = tf.where(in_group, tf.gather(tf.scatter_nd(by_group, g_z, g_shape), col_group,
                                         axis=1), z_vals)
    return Pruned(tf.scatter_nd(where, rgb_k, tf.concat([shape, [3]], 0)),
                  tf.scatter_nd(where, sig_k, shape), z_out,
                  tf.where(heads, tf.scatter_nd(where, g_deltas, shape), deltas),
                  evaluated, tf.cast(m, tf.int32))


class OccupancyEstimator:
    """The occupancy grid as an estimator: its sampling and its update.

    Sampling: which pooled samples of a ray batch reach the field (`sampling`, n_samples
    per ray pruned; `march`, samples along the grid). Update: a refresh follows every
    step s >= warmup with (s - warmup) % every == 0; the first visits every cell, later
    ones a random `fraction` (and as many occupied cells). Refreshes are deterministic in
    (seed, step), so a resumed run refreshes as an uninterrupted one.

    Args:
      grid: the run's OccupancyGrid.
      density_fn: sigma [N] at points [N, 3] (the largest over the run's fields); None
        for an estimator that only samples (rendering, tests).
      warmup, every, fraction: --occ_warmup, --occ_update_every, --occ_update_fraction.
      seed: the run's seed.
    """

    def __init__(self, grid: OccupancyGrid, density_fn: Optional[DensityFn] = None, *,
                 warmup: int = 0, every: int = 1, fraction: float = 1.0, seed: int = 0):
        self.grid, self.density_fn = grid, density_fn
        self.warmup, self.every, self.fraction, self.seed = warmup, every, fraction, seed
        self._fns: Dict[bool, Callable] = {}
        self._occupied: Optional[float] = None
        self.queried_points = 0  # density queries spent on refreshes in this process

    # --- sampling --------------------------------------------------------------------
    def sampling(self, field: Field, points: tf.Tensor, z_vals: tf.Tensor,
                 deltas: tf.Tensor, viewdirs: tf.Tensor, *, early_stop: float,
                 segments: int, noise_std: float, noise_seed: Optional[tf.Tensor],
                 points_per_ray: int = 0) -> Pruned:
        """The field at the pooled samples [R, P] the grid keeps: prune, or with a point
        bound (points_per_ray > 0) prune_merged."""
        opts = dict(early_stop=early_stop, segments=segments, noise_std=noise_std,
                    noise_seed=noise_seed)
        if points_per_ray > 0:
            return prune_merged(field, self.grid, points, z_vals, deltas, viewdirs,
                                points_per_ray=points_per_ray, **opts)
        return prune(field, self.grid, points, z_vals, deltas, viewdirs, **opts)

    def march(self, origins: tf.Tensor, directions: tf.Tensor, near: tf.Tensor,
              far: tf.Tensor, step: float, max_per_ray: int, pool_factor: int, budget,
              seed: Optional[tf.Tensor] = None, kernel: str = "auto"):
        """Samples along the grid, pooled without crossing empty gaps:
        marching.march_pooled over this grid."""
        return marching.march_pooled(origins, directions, near, far, self.grid, step,
                                     max_per_ray, pool_factor, budget, seed=seed,
                                     kernel=kernel)

    # --- update ----------------------------------------------------------------------
    def update(self, step: int) -> bool:
        """Refresh the grid after step `step` when it is due; whether it was."""
        if not self.due(step):
            return False
        self.refresh(step)
        return True

    def due(self, step: int) -> bool:
        return step >= self.warmup and (step - self.warmup) % self.every == 0

    def due_count(self, step: int) -> int:
        """How many refreshes a run has made by the end of step `step` (the steps due()
        marks in 1..step)."""
        if step < self.warmup:
            return 0
        n = (step - self.warmup) // self.every + 1
        return n - 1 if self.warmup == 0 else n  # step 0 is never trained

    def refresh(self, step: int) -> Dict[str, float]:
        """One refresh after step `step`; returns its statistics (queried_points: the
        density queries it spent, occupied_fraction)."""
        full = int(self.grid.refreshes.numpy()) == 0
        if full not in self._fns:
            fraction = 1.0 if full else self.fraction
            self._fns[full] = tf.function(
                lambda seed: self.grid.refresh(self.density_fn, seed, fraction=fraction),
                autograph=False)
        seed = tf.constant([self.seed, 1_000_003 + step], tf.int64)
        out = {k: float(v) for k, v in self._fns[full](seed).items()}
        self.queried_points += int(out["queried_points"])
        self._occupied = out["occupied_fraction"]
        return out

    def catch_up(self, step: int) -> None:
        """Make the refresh a run stopped between step `step` and its refresh missed."""
        if int(self.grid.refreshes.numpy()) < self.due_count(step):
            self.refresh(step)

    @property
    def occupied_fraction(self) -> float:
        """The occupied fraction; it changes only at refreshes (and restores), so it is
        read from the grid once and then kept, not read back every step."""
        if self._occupied is None:
            self._occupied = float(self.grid.occupied_fraction())
        return self._occupied

    def forget(self) -> None:
        """After a restore: the grid's bits came from the checkpoint."""
        self._occupied = None
