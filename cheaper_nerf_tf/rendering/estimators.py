"""The occupancy grid as samplers (nerfacc's OccGridEstimator): which samples of a ray
batch reach the field, and when the grid learns from the field's density.

    OccupancyEstimator     the grid and its refresh schedule (update, catch_up)
    GridSampler            prunes another sampler's pooled samples to the occupied cells
                           (--n_samples per ray: cheaper_occ): samples.Pruned
    MarchingSampler        samples every step along the rays, kept in occupied cells and
                           pooled without crossing empty gaps (marching.py): samples.Packed
    grid_sampler(grid, cfg, aabb)   the one a RenderConfig asks for

Neither runs the field: the pass evaluates the kept points (samples.py), in pieces
along the rays when early stopping is on; pruned samples get sigma = 0, which the
masked compositing drops exactly. The grid itself (its cells, bits and refresh) is
occupancy.py's.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.rendering import marching
from cheaper_nerf_tf.rendering.occupancy import DensityFn, OccupancyGrid
from cheaper_nerf_tf.rendering.outputs import StageOutput
from cheaper_nerf_tf.rendering.samplers import Sampler, from_config
from cheaper_nerf_tf.rendering.samples import Intervals, Packed, Pruned, RayBatch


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


def prune(grid: OccupancyGrid, base: Intervals, points: tf.Tensor, z_vals: tf.Tensor,
          deltas: tf.Tensor, *, early_stop: float, segments: int) -> Pruned:
    """The pooled samples in occupied cells (and, with early stopping, the pieces of
    their rays: equal column ranges).

    Args:
      base: the Intervals before pooling; points: [R, P, 3] the pooled points; z_vals,
        deltas: [R, P] pooled.
    """
    idx, edges, pieces = kept_samples(grid, points, deltas, segments, early_stop)
    segment = tf.cast(tf.searchsorted(edges, idx[:, 1], side="right"), tf.int32)
    return Pruned(base, z_vals, deltas, idx, tf.gather_nd(points, idx),
                  tf.gather_nd(deltas, idx), segment, pieces, early_stop,
                  tf.constant(1, tf.int32))


def prune_merged(grid: OccupancyGrid, base: Intervals, points: tf.Tensor, z_vals: tf.Tensor,
                 deltas: tf.Tensor, *, early_stop: float, segments: int,
                 points_per_ray: int) -> Pruned:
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
    heads = tf.scatter_nd(where, tf.ones_like(g_z, tf.bool), shape)  # a group's first column
    # every column of a kept group takes its mean z, so z stays sorted along the ray
    g_shape = tf.stack([tf.cast(r, tf.int64), groups])
    col_group = tf.range(p, dtype=tf.int64) // m
    in_group = tf.gather(tf.scatter_nd(by_group, tf.ones_like(g_z, tf.bool), g_shape),
                         col_group, axis=1)
    z_out = tf.where(in_group, tf.gather(tf.scatter_nd(by_group, g_z, g_shape), col_group,
                                         axis=1), z_vals)
    d_out = tf.where(heads, tf.scatter_nd(where, g_deltas, shape), deltas)
    return Pruned(base, z_out, d_out, where, g_points, g_deltas, segment, pieces, early_stop,
                  tf.cast(m, tf.int32))


class OccupancyEstimator(Sampler):
    """The occupancy grid and its refresh schedule; GridSampler and MarchingSampler
    sample with it.

    A refresh follows every step s >= warmup with (s - warmup) % every == 0; the first
    visits every cell, later ones a random `fraction` (and as many occupied cells).
    Refreshes are deterministic in (seed, step), so a resumed run refreshes as an
    uninterrupted one.

    Args:
      grid: the run's OccupancyGrid.
      warmup, every, fraction: --occ_warmup, --occ_update_every, --occ_update_fraction.
      seed: the run's seed.
      early_stop, segments: a ray whose transmittance fell below early_stop is not
        evaluated in its later pieces (segments pieces a ray; 0: off).
      points_per_ray: a bound on the field's points a ray (0: none).
    """

    def __init__(self, grid: OccupancyGrid, *, warmup: int = 0, every: int = 1,
                 fraction: float = 1.0, seed: int = 0, early_stop: float = 0.0,
                 segments: int = 1, points_per_ray: int = 0):
        self.grid = grid
        self.warmup, self.every, self.fraction, self.seed = warmup, every, fraction, seed
        self.early_stop, self.segments = float(early_stop), int(segments)
        self.points_per_ray = int(points_per_ray)
        self._fns: Dict[Tuple[bool, DensityFn], Callable] = {}
        self._occupied: Optional[float] = None
        self.queried_points = 0  # density queries spent on refreshes in this process

    def checkpoint_objects(self) -> Dict[str, object]:
        return {"grid": self.grid}

    # --- update ----------------------------------------------------------------------
    def update(self, step: int, density_fn: DensityFn) -> bool:
        """Refresh the grid from density_fn (sigma [N] at points [N, 3]) after step
        `step` when it is due; whether it was."""
        if not self.due(step):
            return False
        self.refresh(step, density_fn)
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

    def refresh(self, step: int, density_fn: DensityFn) -> Dict[str, float]:
        """One refresh after step `step`; returns its statistics (queried_points: the
        density queries it spent, occupied_fraction)."""
        full = int(self.grid.refreshes.numpy()) == 0
        key = (full, density_fn)
        if key not in self._fns:
            fraction = 1.0 if full else self.fraction
            self._fns[key] = tf.function(
                lambda seed: self.grid.refresh(density_fn, seed, fraction=fraction),
                autograph=False)
        seed = tf.constant([self.seed, 1_000_003 + step], tf.int64)
        out = {k: float(v) for k, v in self._fns[key](seed).items()}
        self.queried_points += int(out["queried_points"])
        self._occupied = out["occupied_fraction"]
        return out

    def catch_up(self, step: int, density_fn: DensityFn) -> None:
        """Make the refresh a run stopped between step `step` and its refresh missed."""
        if int(self.grid.refreshes.numpy()) < self.due_count(step):
            self.refresh(step, density_fn)

    @property
    def occupied_fraction(self) -> float:
        """The occupied fraction; it changes only at refreshes (and restores), so it is
        read from the grid once and then kept, not read back every step."""
        if self._occupied is None:
            self._occupied = float(self.grid.occupied_fraction())
        return self._occupied

    def restored(self) -> None:
        """After a restore: the grid's bits came from the checkpoint."""
        self._occupied = None


class GridSampler(OccupancyEstimator):
    """Another sampler's samples (stratified, or coarse-to-fine), pooled, of which the
    field sees only those in occupied cells (and with early stopping only those of rays
    not yet opaque): samples.Pruned. In training, before the grid's first refresh,
    points_per_ray > 0 bounds the points by merging (prune_merged).

    Args: inner: the sampler whose samples are pruned; the rest as OccupancyEstimator.
    """

    def __init__(self, grid: OccupancyGrid, inner: Sampler, **kwargs):
        super().__init__(grid, **kwargs)
        self.inner = inner
        self.passes = inner.passes

    def sample(self, rays: RayBatch, *, pool: int, jitter: Optional[tf.Tensor] = None,
               training: bool = False) -> Pruned:
        return self.prune(self.inner.sample(rays, pool=pool, jitter=jitter, training=training),
                          rays, training)

    def resample(self, rays: RayBatch, samples: Pruned, out: StageOutput, *, pool: int,
                 seed: Optional[tf.Tensor] = None, training: bool = False) -> Pruned:
        return self.prune(self.inner.resample(rays, samples.base, out, pool=pool, seed=seed,
                                              training=training), rays, training)

    def prune(self, base: Intervals, rays: RayBatch, training: bool) -> Pruned:
        """base pooled (p = o + d mean(z) is the mean of the k points: the pooled points,
        directly), then pruned to the grid."""
        z, deltas = base.pooled()
        points = rays.origins[:, None, :] + rays.directions[:, None, :] * z[..., None]
        opts = dict(early_stop=self.early_stop, segments=self.segments)
        if training and self.points_per_ray > 0:
            return prune_merged(self.grid, base, points, z, deltas,
                                points_per_ray=self.points_per_ray, **opts)
        return prune(self.grid, base, points, z, deltas, **opts)


class MarchingSampler(OccupancyEstimator):
    """Samples every `step` world units along each ray, kept where the grid is occupied
    and pooled by the field's factor without crossing empty gaps (marching.py), packed:
    samples.Packed. points_per_ray > 0 bounds the pooled points by pooling more, as
    while the young grid is still mostly occupied: when the K kept samples would give
    more than R * points_per_ray points, every ray is pooled by a larger factor k m,
    the smallest with K / (k m) <= R * points_per_ray (runs that end a group early add
    a few more points).

    Args: step: world units between samples; max_per_ray: candidates a ray at most;
      kernel: the marcher's and compositing's ("auto", "native", "tf"); the rest as
      OccupancyEstimator.
    """

    def __init__(self, grid: OccupancyGrid, *, step: float, max_per_ray: int,
                 kernel: str = "auto", **kwargs):
        super().__init__(grid, **kwargs)
        self.step, self.max_per_ray, self.kernel = float(step), int(max_per_ray), kernel

    def sample(self, rays: RayBatch, *, pool: int, jitter: Optional[tf.Tensor] = None,
               training: bool = False) -> Packed:
        r = rays.num_rays
        budget = tf.maximum(r * self.points_per_ray, 1) if self.points_per_ray > 0 else 0
        pts, kept, factor = marching.march_pooled(
            rays.origins, rays.directions, rays.near, rays.far, self.grid, self.step,
            self.max_per_ray, pool, budget, seed=jitter, kernel=self.kernel)
        deltas = (pts.t_ends - pts.t_starts) * tf.gather(tf.norm(rays.directions, axis=-1),
                                                         pts.ray_ids)
        pieces = max(1, self.segments if self.early_stop > 0 else 1)
        return Packed(pts, kept, factor, deltas, marching.segments_of(pts.order, pieces),
                      pieces, self.early_stop)


def grid_sampler(grid: OccupancyGrid, cfg, aabb, *, seed: int = 0) -> OccupancyEstimator:
    """The grid's sampler a RenderConfig asks for: marching (--render_step != 0 and a
    box), else --n_samples per ray (coarse-to-fine with --n_importance), pruned."""
    schedule = dict(warmup=cfg.occ_warmup, every=cfg.occ_update_every,
                    fraction=cfg.occ_update_fraction, seed=seed, early_stop=cfg.early_stop)
    if cfg.marches(aabb):
        step = marching.step_for(cfg, aabb)
        return MarchingSampler(grid, step=step, max_per_ray=marching.max_per_ray(aabb, step),
                               kernel=cfg.kernels, segments=cfg.segments(True),
                               points_per_ray=cfg.budget_per_ray(True), **schedule)
    return GridSampler(grid, from_config(cfg), segments=cfg.segments(False),
                       points_per_ray=cfg.budget_per_ray(False), **schedule)
