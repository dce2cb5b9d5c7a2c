"""The embedded scene: analytic primitives rendered exactly, written in the Blender layout.

Each primitive (sphere or box) holds a constant density sigma_i and an albedo c_i. The
field is the emission-absorption medium sigma(x) = sum_i sigma_i [x in P_i], with emission
sigma(x) c(x) = sum_i sigma_i c_i(x, d) [x in P_i]. Shading is Lambertian from one light,
using the normal where the ray's line enters the primitive. That normal depends only on
the line, so along any ray the medium is piecewise constant and the volume-rendering
integral has a closed form per interval (`render_exact`): with optical depth
tau = sigma |d| L over an interval of length L, the transmittance falls by exp(-tau) and
the interval contributes T (1 - exp(-tau)) c.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Dict, Sequence, Tuple

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.rendering import rays

# version 2 writes 200 test views, so that every 8th gives the 25 that quality is quoted on
GENERATOR_VERSION = 2
CAMERA_ANGLE_X = 0.6911112070083618  # the NeRF synthetic scenes' field of view
NEAR, FAR = 2.0, 6.0
AABB = np.array([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]], np.float32)


@dataclasses.dataclass(frozen=True)
class Primitive:
    """A sphere (size = [radius]) or an axis-aligned box (size = half extents [3])."""

    kind: str
    center: Tuple[float, float, float]
    size: Tuple[float, ...]
    density: float
    color: Tuple[float, float, float]


DEFAULT_PRIMITIVES = (
    # very dense, near-opaque: any chord through it has optical depth > 30
    Primitive("sphere", (0.0, 0.0, 0.1), (0.55,), 300.0, (0.85, 0.25, 0.2)),
    # thin and semi-transparent: a glass table top 0.08 thick, vertical transmittance 0.62
    Primitive("box", (0.0, 0.0, -0.55), (1.0, 1.0, 0.04), 6.0, (0.2, 0.45, 0.9)),
    Primitive("box", (0.75, 0.55, -0.2), (0.22, 0.22, 0.3), 40.0, (0.25, 0.8, 0.3)),
    Primitive("sphere", (-0.8, 0.5, 0.05), (0.3,), 15.0, (0.95, 0.8, 0.2)),
)


class AnalyticScene:
    """Density, colour and exact renderings of a set of primitives.

    All methods take and return TensorFlow tensors (numpy arrays are accepted); pass
    float64 inputs for reference-quality results.
    """

    def __init__(self, primitives: Sequence[Primitive] = DEFAULT_PRIMITIVES,
                 light: Sequence[float] = (0.4, -0.5, 0.8), ambient: float = 0.35):
        self.primitives = tuple(primitives)
        light = np.asarray(light, np.float64)
        self.light = light / np.linalg.norm(light)
        self.ambient = float(ambient)
        self.aabb = AABB

    # --- geometry -------------------------------------------------------------------
    def _intersect(self, prim: Primitive, o: tf.Tensor, d: tf.Tensor):
        """Entry/exit parameters of the line o + t d, and the entry normal.

        Args: o, d: [..., 3]. Returns t_in [...], t_out [...] (t_in >= t_out: a miss),
        normal [..., 3].
        """
        dt = o.dtype
        c = tf.constant(prim.center, dt)
        if prim.kind == "sphere":
            r = prim.size[0]
            oc = o - c
            a = tf.reduce_sum(d * d, -1)
            b = tf.reduce_sum(oc * d, -1)
            disc = b * b - a * (tf.reduce_sum(oc * oc, -1) - r * r)
            hit = disc > 0
            sq = tf.sqrt(tf.where(hit, disc, tf.zeros_like(disc)))
            t_in = tf.where(hit, (-b - sq) / a, tf.ones_like(a))
            t_out = tf.where(hit, (-b + sq) / a, -tf.ones_like(a))
            normal = (oc + t_in[..., None] * d) / r
            return t_in, t_out, normal
        half = tf.constant(prim.size, dt)
        safe_d = tf.where(tf.abs(d) < 1e-12, tf.ones_like(d) * 1e-12, d)
        t0 = (c - half - o) / safe_d
        t1 = (c + half - o) / safe_d
        t_lo, t_hi = tf.minimum(t0, t1), tf.maximum(t0, t1)
        t_in, t_out = tf.reduce_max(t_lo, -1), tf.reduce_min(t_hi, -1)
        axis = tf.one_hot(tf.argmax(t_lo, -1), 3, dtype=dt)
        normal = -tf.sign(safe_d) * axis
        return t_in, t_out, normal

    def _shade(self, prim: Primitive, normal: tf.Tensor) -> tf.Tensor:
        light = tf.constant(self.light, normal.dtype)
        lambert = tf.maximum(tf.reduce_sum(normal * light, -1, keepdims=True), 0.0)
        return tf.constant(prim.color, normal.dtype) * (self.ambient + (1 - self.ambient) * lambert)

    # --- the field ------------------------------------------------------------------
    def field(self, points: tf.Tensor, viewdirs: tf.Tensor) -> Tuple[tf.Tensor, tf.Tensor]:
        """The renderer's field contract.

        Args:
          points: [R, S, 3]; viewdirs: [R, 3] (the ray's direction).
        Returns:
          rgb [R, S, 3] and sigma [R, S], in the dtype of points.
        """
        points = tf.convert_to_tensor(points)
        d = tf.broadcast_to(tf.cast(viewdirs, points.dtype)[:, None, :], tf.shape(points))
        sigma = tf.zeros(tf.shape(points)[:-1], points.dtype)
        emission = tf.zeros_like(points)
        for prim in self.primitives:
            t_in, t_out, normal = self._intersect(prim, points, d)
            inside = tf.cast(self._contains(prim, points), points.dtype)
            s = prim.density * inside
            sigma += s
            emission += s[..., None] * self._shade(prim, normal)
        rgb = tf.math.divide_no_nan(emission, sigma[..., None])
        return rgb, sigma

    def _contains(self, prim: Primitive, x: tf.Tensor) -> tf.Tensor:
        c = tf.constant(prim.center, x.dtype)
        if prim.kind == "sphere":
            return tf.reduce_sum((x - c) ** 2, -1) < prim.size[0] ** 2
        return tf.reduce_all(tf.abs(x - c) < tf.constant(prim.size, x.dtype), -1)

    def density(self, points: tf.Tensor) -> tf.Tensor:
        """sigma at points [..., 3] -> [...]."""
        points = tf.convert_to_tensor(points)
        total = tf.zeros(tf.shape(points)[:-1], points.dtype)
        for prim in self.primitives:
            total += prim.density * tf.cast(self._contains(prim, points), points.dtype)
        return total

    def box_occupancy(self, bounds) -> np.ndarray:
        """Exactly whether each box [N, 2, 3] (lower, upper corner) overlaps a primitive,
        i.e. holds points of non-zero density (an open overlap: touching is not enough)."""
        bounds = np.asarray(bounds, np.float64)
        lo, hi = bounds[:, 0], bounds[:, 1]
        hit = np.zeros(len(bounds), bool)
        for prim in self.primitives:
            c = np.asarray(prim.center)
            if prim.kind == "sphere":
                nearest = np.clip(c, lo, hi)
                hit |= np.sum((nearest - c) ** 2, -1) < prim.size[0] ** 2
            else:
                half = np.asarray(prim.size)
                hit |= np.all((lo < c + half) & (hi > c - half), -1)
        return hit

    # --- exact rendering --------------------------------------------------------------
    def render_exact(self, origins, directions, near, far) -> Dict[str, tf.Tensor]:
        """Closed-form volume rendering of rays [R, 3] over [near, far] (float64).

        Returns rgb [R, 3] (no background), depth [R] (the expected termination
        parameter, sum over intervals of integral t sigma T dt, as NeRF's depth map),
        acc [R] (opacity 1 - T(far)).
        """
        o = tf.cast(origins, tf.float64)
        d = tf.cast(directions, tf.float64)
        r = tf.shape(o)[0]
        near = tf.broadcast_to(tf.cast(near, tf.float64), [r])
        far = tf.broadcast_to(tf.cast(far, tf.float64), [r])
        bounds, colors, dens = [near, far], [], []
        hits = []
        for prim in self.primitives:
            t_in, t_out, normal = self._intersect(prim, o, d)
            t_in = tf.clip_by_value(t_in, near, far)
            t_out = tf.clip_by_value(t_out, near, far)
            bounds += [t_in, t_out]
            hits.append((t_in, t_out))
            colors.append(self._shade(prim, normal))
            dens.append(prim.density)
        ts = tf.sort(tf.stack(bounds, -1), axis=-1)  # [R, 2P + 2]
        lo, hi = ts[:, :-1], ts[:, 1:]
        mid = 0.5 * (lo + hi)
        length = hi - lo
        sigma = tf.zeros_like(mid)
        emission = tf.zeros(tf.concat([tf.shape(mid), [3]], 0), tf.float64)
        for (t_in, t_out), col, s in zip(hits, colors, dens):
            inside = tf.cast((mid > t_in[:, None]) & (mid < t_out[:, None]), tf.float64)
            sigma += s * inside
            emission += (s * inside)[..., None] * col[:, None, :]
        sig = sigma * tf.norm(d, axis=-1, keepdims=True)  # per unit of t
        tau = sig * length
        trans = tf.exp(-tf.math.cumsum(tau, axis=-1, exclusive=True))
        one_minus = -tf.math.expm1(-tau)
        weights = trans * one_minus
        color = tf.math.divide_no_nan(emission, sigma[..., None])
        rgb = tf.reduce_sum(weights[..., None] * color, 1)
        # integral over [lo, lo + L] of t sig exp(-sig (t - lo)) dt, times T at lo
        safe = tf.where(sig > 0, sig, tf.ones_like(sig))
        inner = tf.where(sig > 0, one_minus / safe - length * tf.exp(-tau), tf.zeros_like(sig))
        depth = tf.reduce_sum(trans * (lo * one_minus + inner), 1)
        acc = 1.0 - tf.exp(-tf.reduce_sum(tau, -1))
        return {"rgb": rgb, "depth": depth, "acc": acc}


def camera_poses(n: int, seed: int, random: bool) -> np.ndarray:
    """[n, 4, 4] cameras 4 units from the origin, looking at it.

    random: azimuth uniform, elevation uniform in [10, 60] degrees (a training set);
    else an orbit at 30 degrees elevation (held-out views).
    """
    if random:
        rng = np.random.default_rng(seed)
        az = rng.uniform(-180.0, 180.0, n)
        el = rng.uniform(10.0, 60.0, n)
    else:
        az = np.linspace(-180.0, 180.0, n, endpoint=False) + 180.0 / n
        el = np.full(n, 30.0)
    return np.stack([rays.orbit_pose(a, -e, 4.0) for a, e in zip(az, el)])


def write_scene(root: str, size: int = 64, n_train: int = 100, n_val: int = 8,
                n_test: int = 200, scene: AnalyticScene | None = None) -> None:
    """Render the analytic scene exactly into a Blender-layout folder (RGBA PNGs)."""
    import imageio.v3 as iio

    scene = scene or AnalyticScene()
    focal = 0.5 * size / np.tan(0.5 * CAMERA_ANGLE_X)
    counts = {"train": (n_train, True, 1), "val": (n_val, False, 2), "test": (n_test, False, 3)}
    for split, (n, random, seed) in counts.items():
        os.makedirs(os.path.join(root, split), exist_ok=True)
        poses = camera_poses(n, seed, random)
        frames = []
        for i, c2w in enumerate(poses):
            o, d = rays.image_rays(size, size, focal, c2w)
            out = scene.render_exact(tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3]), NEAR, FAR)
            acc = out["acc"].numpy().reshape(size, size, 1)
            rgb = out["rgb"].numpy().reshape(size, size, 3)
            straight = np.where(acc > 1e-8, rgb / np.maximum(acc, 1e-8), 0.0)
            rgba = np.concatenate([straight, acc], -1)
            png = np.clip(np.round(rgba * 255.0), 0, 255).astype(np.uint8)
            iio.imwrite(os.path.join(root, split, f"r_{i}.png"), png)
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as f:
            json.dump({"camera_angle_x": CAMERA_ANGLE_X, "frames": frames}, f, indent=1)
    with open(os.path.join(root, "scene.json"), "w") as f:
        json.dump(_stamp(size, scene), f, indent=1)


def _stamp(size: int, scene: AnalyticScene) -> dict:
    return {"generator_version": GENERATOR_VERSION, "size": size,
            "primitives": [dataclasses.asdict(p) for p in scene.primitives]}


def ensure_scene(root: str, size: int = 64) -> str:
    """Write the embedded scene into root unless an identical one is already there."""
    stamp_path = os.path.join(root, "scene.json")
    want = json.loads(json.dumps(_stamp(size, AnalyticScene())))
    if os.path.isfile(stamp_path):
        try:
            with open(stamp_path) as f:
                if json.load(f) == want:
                    return root
        except (OSError, json.JSONDecodeError):
            pass
    write_scene(root, size=size)
    return root
