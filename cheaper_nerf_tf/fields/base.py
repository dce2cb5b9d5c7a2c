"""The field contract: what the renderer, the grid refresh and the exporters query.

    field.pool_factor = k                    1: one MLP point per sample
    field(points [R, S, 3], viewdirs [R, 3]) -> rgb [R, S / k, 3], sigma [R, S / k]
    field.query(points [N, 3], viewdirs [N, 3]) -> rgb [N, 3], sigma [N]
    field.density(points [N, 3]) -> sigma [N]

The call pools every k consecutive samples into one point (their mean) before the field
runs; query takes flat points that are pooled already (the pruned samples of
rendering/pipeline.py); density serves the occupancy grid. rgb lies in [0, 1] and
sigma >= 0, both float32 whatever precision the field's MLPs run in. The keyword
arguments noise_std and noise_seed add the reference's density noise in training.
NeRFField (nerf.py) and HashField (hash_field.py) are fields; PooledField makes one of
a plain per-point function (the analytic scene's, a test's).
"""

from __future__ import annotations

from typing import Callable, Protocol, Tuple, runtime_checkable

import tensorflow as tf

from cheaper_nerf_tf.fields.pooling import group_mean


@runtime_checkable
class Field(Protocol):
    pool_factor: int

    def __call__(self, points: tf.Tensor, viewdirs: tf.Tensor, **noise
                 ) -> Tuple[tf.Tensor, tf.Tensor]: ...

    def query(self, points: tf.Tensor, viewdirs: tf.Tensor, **noise
              ) -> Tuple[tf.Tensor, tf.Tensor]: ...

    def density(self, points: tf.Tensor) -> tf.Tensor: ...


class PooledField:
    """A Field of a per-point function fn(points [R, S, 3], viewdirs [R, 3]) -> (rgb
    [R, S, 3], sigma [R, S]) that pools every pool_factor samples first: the pooled-point
    embedding's geometry without a network, so that the renderer's quadrature can be
    measured against an analytic scene's exact answer."""

    def __init__(self, fn: Callable[..., Tuple[tf.Tensor, tf.Tensor]], pool_factor: int = 1):
        self.fn = fn
        self.pool_factor = int(pool_factor)

    def __call__(self, points, viewdirs, **noise):
        return self.fn(group_mean(points, self.pool_factor), viewdirs)

    def query(self, points, viewdirs, **noise):
        rgb, sigma = self.fn(points[:, None, :], viewdirs)
        return rgb[:, 0], sigma[:, 0]

    def density(self, points):
        return self.query(points, tf.zeros_like(points))[1]
