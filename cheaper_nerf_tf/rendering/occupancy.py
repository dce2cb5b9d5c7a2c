"""An occupancy grid that prunes empty space before the MLP (NSVF, Instant-NGP, nerfacc).

A binary grid of R^3 cells over the scene's box holds, per cell, an estimate of the
largest opacity sigma * step_size the field gives there. Samples in cells whose estimate
is at or below the threshold are dropped before the MLP runs; samples outside the box are
always dropped. The estimate is refreshed from the model's own density:

    est[c] <- max(decay * est[c], sigma(x_c) * step_size)     for the visited cells c
    occupied = est > min(mean(est), threshold)

with x_c a jittered point in cell c. A refresh visits every cell (the first one, at the
end of the warm-up) or a random subset plus as many cells drawn from the occupied ones
(later ones), so cells that empty out are found quickly and cells that fill up are found
eventually. Until the first refresh every cell is occupied: nothing is pruned.

The grid is a tf.Module: its variables (estimate, bits, refresh count) are saved in the
run's checkpoints and restored on resume.

Cells are numbered i = (ix * R + iy) * R + iz, ix along x.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import numpy as np
import tensorflow as tf

DensityFn = Callable[[tf.Tensor], tf.Tensor]


class OccupancyGrid(tf.Module):
    """Binary occupancy over an axis-aligned box.

    Args:
      aabb: [2, 3] the box's lower and upper corners.
      resolution: R cells per axis.
      threshold: cells whose opacity estimate is at or below min(mean, threshold) are empty.
      decay: per-visit decay of a cell's estimate (1: never forget).
      step_size: the sample spacing the opacity is measured over (sigma * step_size).
    """

    def __init__(self, aabb, resolution: int = 64, *, threshold: float = 0.01,
                 decay: float = 0.95, step_size: float = 1.0, name: str = "occupancy"):
        super().__init__(name=name)
        aabb = np.asarray(aabb, np.float32).reshape(2, 3)
        if resolution < 1 or np.any(aabb[1] <= aabb[0]):
            raise ValueError(f"an occupancy grid needs resolution >= 1 and a box with "
                             f"lower < upper corner, got {resolution} and {aabb.tolist()}")
        self.resolution = int(resolution)
        self.num_cells = self.resolution ** 3
        self.threshold = float(threshold)
        self.decay = float(decay)
        self.step_size = float(step_size)
        self.lower = tf.constant(aabb[0])
        self.upper = tf.constant(aabb[1])
        self.cell_size = tf.constant((aabb[1] - aabb[0]) / self.resolution)
        self.estimate = tf.Variable(tf.zeros([self.num_cells]), trainable=False,
                                    name="estimate")
        self.occupied = tf.Variable(tf.ones([self.num_cells], tf.bool), trainable=False,
                                    name="occupied")
        self.refreshes = tf.Variable(0, dtype=tf.int64, trainable=False, name="refreshes")

    # --- queries --------------------------------------------------------------------------
    def cell_index(self, points: tf.Tensor):
        """Cells of points [..., 3] -> (index [...] int32, inside [...] bool).

        Points outside the box get index 0 and inside = False.
        """
        points = tf.cast(points, tf.float32)
        inside = tf.reduce_all((points >= self.lower) & (points <= self.upper), -1)
        ijk = tf.cast(tf.floor((points - self.lower) / self.cell_size), tf.int32)
        ijk = tf.clip_by_value(ijk, 0, self.resolution - 1)  # the upper faces belong inside
        r = self.resolution
        idx = (ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]
        return tf.where(inside, idx, tf.zeros_like(idx)), inside

    def query(self, points: tf.Tensor) -> tf.Tensor:
        """Whether points [..., 3] lie in occupied cells inside the box -> bool [...]."""
        idx, inside = self.cell_index(points)
        return inside & tf.gather(self.occupied, idx)

    def occupied_fraction(self) -> tf.Tensor:
        return tf.reduce_mean(tf.cast(self.occupied, tf.float32))

    def cell_points(self, cells: tf.Tensor, jitter: Optional[tf.Tensor] = None) -> tf.Tensor:
        """Points [N, 3] in cells [N]: at offset jitter [N, 3] in [0, 1) (None: centres)."""
        cells = tf.cast(cells, tf.int32)
        r = self.resolution
        ijk = tf.stack([cells // (r * r), cells // r % r, cells % r], -1)
        offset = 0.5 if jitter is None else jitter
        return self.lower + (tf.cast(ijk, tf.float32) + offset) * self.cell_size

    def cell_bounds(self) -> tf.Tensor:
        """[num_cells, 2, 3] every cell's lower and upper corner."""
        lo = self.cell_points(tf.range(self.num_cells), tf.zeros([self.num_cells, 3]))
        return tf.stack([lo, lo + self.cell_size], 1)

    # --- refresh ----------------------------------------------------------------------------
    def refresh(self, density_fn: DensityFn, seed: tf.Tensor, *, fraction: float = 1.0,
                samples_per_cell: int = 1, chunk: int = 65536,
                dilation: int = 0) -> Dict[str, tf.Tensor]:
        """Re-estimate visited cells from density_fn(points [N, 3]) -> sigma [N].

        fraction >= 1 visits every cell; otherwise fraction * num_cells random cells and
        as many random occupied ones (drawn with replacement). Each visit evaluates
        samples_per_cell jittered points and keeps their largest density. dilation > 0
        marks the neighbours (within that many cells) of occupied cells occupied too: a
        conservative grid for sub-sampled fields.

        Returns {'points': density evaluations, 'occupied_fraction': after the refresh}.
        """
        seeds = tf.random.experimental.stateless_split(tf.cast(seed, tf.int64), 3)
        if fraction >= 1.0:
            cells = tf.range(self.num_cells, dtype=tf.int32)
        else:
            n = max(int(round(fraction * self.num_cells)), 1)
            uniform = tf.random.stateless_uniform([n], seeds[0], 0, self.num_cells, tf.int32)
            occ = tf.cast(tf.where(self.occupied)[:, 0], tf.int32)
            count = tf.shape(occ)[0]
            pick = tf.random.stateless_uniform([n], seeds[1], 0, tf.maximum(count, 1),
                                               tf.int32)
            from_occ = tf.gather(tf.concat([occ, [0]], 0), pick)  # cell 0 if none is occupied
            cells = tf.concat([uniform, from_occ], 0)
        cells = tf.tile(cells, [samples_per_cell])
        jitter = tf.random.stateless_uniform(tf.concat([tf.shape(cells), [3]], 0), seeds[2])
        points = self.cell_points(cells, jitter)
        total = int(points.shape[0])  # static: the cell count does not depend on the bits
        sigma = tf.concat([tf.reshape(tf.cast(density_fn(points[i:i + chunk]), tf.float32), [-1])
                           for i in range(0, total, chunk)], 0)
        sigma = tf.where(tf.math.is_finite(sigma), sigma, tf.fill(tf.shape(sigma), 1e30))
        self._apply(cells, sigma * self.step_size, dilation)
        return {"queried_points": tf.size(sigma), "occupied_fraction": self.occupied_fraction()}

    def _apply(self, cells: tf.Tensor, opacity: tf.Tensor, dilation: int) -> None:
        # a count and a segment max: the same bits as scatter_nd and tensor_scatter_nd_max
        # from zeros, at a third of their time (3 of a refresh's 16 ms on lego_100)
        visited = tf.math.bincount(cells, minlength=self.num_cells,
                                   maxlength=self.num_cells) > 0
        fresh = tf.maximum(tf.math.unsorted_segment_max(opacity, cells, self.num_cells), 0.0)
        est = tf.where(visited, tf.maximum(self.estimate * self.decay, fresh), self.estimate)
        self.estimate.assign(est)
        bits = est > tf.minimum(tf.reduce_mean(est), self.threshold)
        if dilation > 0:
            r, size = self.resolution, 2 * dilation + 1
            grid = tf.reshape(tf.cast(bits, tf.float32), [1, r, r, r, 1])
            grid = tf.nn.max_pool3d(grid, size, 1, "SAME")
            bits = tf.reshape(grid, [-1]) > 0
        self.occupied.assign(bits)
        self.refreshes.assign_add(1)

    def set_occupied(self, bits) -> None:
        """Replace the bits (for tests and analytic scenes): bits [num_cells] bool."""
        self.occupied.assign(tf.reshape(tf.cast(bits, tf.bool), [self.num_cells]))
