"""What a sampler gives a pass: a ray batch's samples, in one of three layouts, each
knowing how the field is asked about them and how they are composited.

    Intervals   S samples on every ray [R, S]; the field sees them all and pools k
                consecutive ones itself (vanilla, Cheaper-NeRF, the proposal rounds)
    Pruned      Intervals already pooled, of which only the points an occupancy grid
                keeps are evaluated (flat [N]); the rest keep sigma = 0 in [R, P]
    Packed      samples along the grid, flat [K] with sorted ray ids (nerfacc's layout)

Each has evaluate(field, rays, noise) -> Evaluated and composite(evaluated, ...) ->
StageOutput; the pipeline (pipeline.py) calls the two and never asks which layout it
holds. Samplers (samplers.py, estimators.py, proposal.py) build them without running
the field: sampling only places points, a pass queries them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.fields.base import Field
from cheaper_nerf_tf.rendering import compositing, marching, regularizers, sampling
from cheaper_nerf_tf.rendering.outputs import StageOutput


class RayBatch(NamedTuple):
    """R rays: origins, directions (not necessarily unit), viewdirs [R, 3]; near, far [R]
    (already clipped to the scene box where the run clips)."""

    origins: tf.Tensor
    directions: tf.Tensor
    viewdirs: tf.Tensor
    near: tf.Tensor
    far: tf.Tensor

    @property
    def num_rays(self) -> tf.Tensor:
        return tf.shape(self.origins)[0]


class Noise(NamedTuple):
    """The reference's density noise for one pass: std 0 or seed None adds none."""

    std: float = 0.0
    seed: Optional[tf.Tensor] = None

    def kwargs(self) -> dict:
        return ({"noise_std": self.std, "noise_seed": self.seed}
                if self.std > 0 and self.seed is not None else {})


class Evaluated(NamedTuple):
    """The field's answers at a pass's samples: rgb [..., 3] and sigma [...] in the
    layout's shape, count [] the points evaluated, pool [] the pool factor used."""

    rgb: tf.Tensor
    sigma: tf.Tensor
    count: tf.Tensor
    pool: tf.Tensor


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
        # one piece holds every point in order: no selection and no scatter back (that
        # pair is an identity here, and cost 1.2 ms of a 27-ms lego_100 step)
        rgb, sigma = field.query(points, views, **Noise(noise_std, seeds[0]).kwargs())
        return tf.cast(rgb, tf.float32), tf.cast(sigma, tf.float32), tf.shape(points)[0]
    tau_max = -math.log(early_stop) if early_stop > 0 else None
    tau = tf.zeros([num_rays])
    idxs, rgbs, sigmas = [], [], []
    for g in range(segments):
        sel = segment == g
        if tau_max is not None and g > 0:
            sel &= tf.gather(tau < tau_max, ray_ids)
        idx = tf.where(sel)[:, 0]
        rgb_k, sig_k = field.query(tf.gather(points, idx), tf.gather(views, idx),
                                   **Noise(noise_std, seeds[g]).kwargs())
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


def _dense_output(out: dict, sigma: tf.Tensor, ev: Evaluated, z: tf.Tensor,
                  samples: tf.Tensor, dist: Optional[tf.Tensor]) -> StageOutput:
    return StageOutput(out["rgb"], out["depth"], out["disp"], out["acc"],
                       composited=out["composited"], mlp_points=ev.count,
                       live_points=tf.math.count_nonzero(sigma > 0, dtype=tf.int32),
                       pool=ev.pool, samples=samples, weights=out["weights"], z_vals=z,
                       distortion=dist)


@dataclasses.dataclass(frozen=True)
class Intervals:
    """S samples on each of R rays, evaluated and composited dense.

    z [R, S]: where each sample's point sits (ray parameter); deltas [R, S]: its interval
    in world units, measured before pooling (so k pooled samples own their union);
    pool: the field's pool factor k (S divisible by k); edges [R, S + 1]: the intervals'
    edges where the sampler has them (the proposal rounds: distortion over them), else
    None (each pooled sample's interval then starts at its mean z); rounds: the
    proposal rounds' (edges, weights), for the interlevel loss; near_scaling: the
    field's gradients at each sample scaled by regularizers.near_camera_scale of its
    distance from the camera (an unbounded scene's floaters), within near_reach of it.
    """

    z: tf.Tensor
    deltas: tf.Tensor
    pool: int
    edges: Optional[tf.Tensor] = None
    rounds: Tuple = ()
    near_scaling: bool = False
    near_reach: float = 1.0

    def pooled(self) -> Tuple[tf.Tensor, tf.Tensor]:
        """z and deltas pooled by k: [R, S / k] each (sampling.pool_samples)."""
        return sampling.pool_samples(self.z, self.deltas, self.pool)

    def evaluate(self, field: Field, rays: RayBatch, noise: Noise) -> Evaluated:
        points = rays.origins[:, None, :] + rays.directions[:, None, :] * self.z[..., None]
        rgb, sigma = field(points, rays.viewdirs, **noise.kwargs())
        if self.near_scaling:
            z = self.pooled()[0]
            scale = regularizers.near_camera_scale(
                z * tf.norm(rays.directions, axis=-1, keepdims=True), self.near_reach)
            rgb = regularizers.scale_gradient(rgb, scale[..., None])
            sigma = regularizers.scale_gradient(sigma, scale)
        return Evaluated(rgb, sigma, tf.size(sigma), tf.constant(self.pool, tf.int32))

    def composite(self, ev: Evaluated, rays: RayBatch, background: tf.Tensor, *,
                  use_mask: bool, threshold: float, distortion: bool,
                  kernel: str = "auto") -> StageOutput:
        z, deltas = self.pooled()
        out = compositing.render_samples(ev.rgb, ev.sigma, z, deltas, background,
                                         use_mask=use_mask, threshold=threshold)
        dist = None
        if distortion:
            if self.edges is not None:
                e = self.edges[:, ::self.pool]  # [R, S / k + 1]
                dist = regularizers.distortion_dense(out["weights"], e[:, :-1],
                                                     e[:, 1:] - e[:, :-1])
            else:
                dist = _distortion_from_deltas(out["weights"], z, deltas, rays)
        return _dense_output(out, ev.sigma, ev, z, tf.size(self.z), dist)


def _distortion_from_deltas(weights, z, deltas, rays: RayBatch) -> tf.Tensor:
    """Each pooled sample's interval starting at its z, as compute_deltas measures it."""
    widths = deltas / tf.norm(rays.directions, axis=-1, keepdims=True)
    return regularizers.distortion_dense(weights, tf.cast(z, tf.float32),
                                         tf.cast(widths, tf.float32))


@dataclasses.dataclass(frozen=True)
class Pruned:
    """Pooled samples [R, P] of which the field evaluates only the N an occupancy grid
    keeps (estimators.py); composited dense, the others with sigma = 0.

    base: the Intervals before pruning (a fine pass resamples from them); z, deltas
    [R, P]: the pooled samples (a merged group's mean z in all its columns, its summed
    delta in its first); where [N, 2] int64 (ray, column) of the evaluated points;
    points [N, 3]; point_deltas [N]; segment [N] int32: the piece of its ray a point
    belongs to (early stopping, query_in_segments); pieces: how many;
    early_stop: the transmittance below which later pieces are skipped; merge [] int32:
    columns merged per group (1: plain pruning).
    """

    base: Intervals
    z: tf.Tensor
    deltas: tf.Tensor
    where: tf.Tensor
    points: tf.Tensor
    point_deltas: tf.Tensor
    segment: tf.Tensor
    pieces: int
    early_stop: float
    merge: tf.Tensor

    def evaluate(self, field: Field, rays: RayBatch, noise: Noise) -> Evaluated:
        r = rays.num_rays
        ray_ids = self.where[:, 0]
        rgb_k, sig_k, count = query_in_segments(
            field, self.points, tf.gather(rays.viewdirs, ray_ids), ray_ids, self.point_deltas,
            self.segment, r, segments=self.pieces, early_stop=self.early_stop,
            noise_std=noise.std, noise_seed=noise.seed)
        shape = tf.shape(self.z, out_type=tf.int64)
        return Evaluated(tf.scatter_nd(self.where, rgb_k, tf.concat([shape, [3]], 0)),
                         tf.scatter_nd(self.where, sig_k, shape), count,
                         self.merge * self.base.pool)

    def composite(self, ev: Evaluated, rays: RayBatch, background: tf.Tensor, *,
                  use_mask: bool, threshold: float, distortion: bool,
                  kernel: str = "auto") -> StageOutput:
        out = compositing.render_samples(ev.rgb, ev.sigma, self.z, self.deltas, background,
                                         use_mask=use_mask, threshold=threshold)
        dist = (_distortion_from_deltas(out["weights"], self.z, self.deltas, rays)
                if distortion else None)
        return _dense_output(out, ev.sigma, ev, self.z, tf.size(self.base.z), dist)


@dataclasses.dataclass(frozen=True)
class Packed:
    """Samples along the grid, pooled, packed flat (marching.Packed: sorted ray ids,
    each ray's samples contiguous and in order), evaluated and composited packed.

    samples: the pooled marching.Packed; kept []: samples in occupied cells before
    pooling; factor []: the pool factor used; deltas [K]: world lengths; segment [K]
    int32, pieces, early_stop: as Pruned's.
    """

    samples: marching.Packed
    kept: tf.Tensor
    factor: tf.Tensor
    deltas: tf.Tensor
    segment: tf.Tensor
    pieces: int
    early_stop: float

    def evaluate(self, field: Field, rays: RayBatch, noise: Noise) -> Evaluated:
        pts = self.samples
        rgb, sigma, count = query_in_segments(
            field, pts.points, tf.gather(rays.viewdirs, pts.ray_ids), pts.ray_ids, self.deltas,
            self.segment, rays.num_rays, segments=self.pieces, early_stop=self.early_stop,
            noise_std=noise.std, noise_seed=noise.seed)
        return Evaluated(rgb, sigma, count, self.factor)

    def composite(self, ev: Evaluated, rays: RayBatch, background: tf.Tensor, *,
                  use_mask: bool, threshold: float, distortion: bool,
                  kernel: str = "auto") -> StageOutput:
        """Cheaper-NeRF's density mask on the packed samples, then render_packed; where
        the mask drops nothing (the grid has left only live points, the common case) the
        masks and their gradients are skipped: 0.9 ms of a 25-ms lego_100 step for the
        same tensors (docs/roofline.md)."""
        pts, sigma = self.samples, ev.sigma
        keep = sigma > (threshold if use_mask else -1.0)
        packed = [pts.ray_ids, ev.rgb, sigma, pts.t_points, self.deltas]
        if distortion:
            packed += [pts.t_starts, pts.t_ends]
        ray_ids, rgb, sigma_k, t_points, deltas, *ends = tf.cond(
            tf.reduce_all(keep), lambda: packed,
            lambda: [tf.boolean_mask(x, keep) for x in packed])
        num_rays = rays.num_rays
        out = compositing.render_packed(rgb, sigma_k, t_points, deltas, ray_ids, num_rays,
                                        background, kernel=kernel)
        dist = None
        if distortion:
            dist = regularizers.distortion_packed(out["weights"], ends[0], ends[1], ray_ids,
                                                  num_rays)
        return StageOutput(out["rgb"], out["depth"], out["disp"], out["acc"],
                           composited=tf.reduce_sum(tf.cast(keep, tf.int32)),
                           mlp_points=ev.count,
                           live_points=tf.math.count_nonzero(sigma > 0, dtype=tf.int32),
                           pool=ev.pool, samples=self.kept, distortion=dist)
