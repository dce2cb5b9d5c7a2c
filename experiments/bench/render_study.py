"""The renderer alone on the embedded analytic scene: the quadrature's error against the exact
colour and depth, against its run time, for samples per ray N and pool factors k."""

from __future__ import annotations

import time
from typing import Callable, Dict

import numpy as np


def render_study(quick: bool, log: Callable = print) -> Dict:
    """Quadrature error against exact colour and depth on the analytic scene, vs time."""
    import tensorflow as tf

    from cheaper_nerf_tf.data import procedural
    from cheaper_nerf_tf.fields.base import PooledField
    from cheaper_nerf_tf.methods import render_config
    from cheaper_nerf_tf.rendering import pipeline, rays

    scene = procedural.AnalyticScene()
    size = 16 if quick else 64
    focal = 0.5 * size / np.tan(0.5 * procedural.CAMERA_ANGLE_X)
    c2w = procedural.camera_poses(1, seed=3, random=False)[0]
    o, d = rays.image_rays(size, size, focal, c2w)
    o, d = tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3])
    batch = {"origins": o, "directions": d, "viewdirs": tf.math.l2_normalize(d, -1)}
    exact = scene.render_exact(o, d, procedural.NEAR, procedural.FAR)
    ex_rgb, ex_depth = exact["rgb"].numpy(), exact["depth"].numpy()
    results = []
    for n in ((16, 32) if quick else (16, 32, 64, 128, 256)):
        for k in ((1, 4) if quick else (1, 2, 4, 8)):
            if n % k:
                continue
            cfg = render_config(method="cheaper" if k > 1 else "vanilla", n_samples=n,
                               pool_factor=k, perturb=False)
            field = PooledField(scene.field, k)
            fn = tf.function(lambda b, cfg=cfg, field=field: pipeline.render_rays(
                field, None, b, procedural.NEAR, procedural.FAR, tf.zeros(3), cfg).coarse)
            out = fn(batch)  # trace
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                out = fn(batch)
                out.rgb.numpy()
                times.append(time.perf_counter() - t0)
            err_rgb = np.abs(out.rgb.numpy() - ex_rgb)
            err_depth = np.abs(out.depth.numpy() - ex_depth)
            results.append({"n_samples": n, "pool_factor": k, "field_points_per_ray": n // k,
                            "seconds": float(np.median(times)),
                            "rgb_mean_abs_error": float(err_rgb.mean()),
                            "rgb_max_abs_error": float(err_rgb.max()),
                            "depth_mean_abs_error": float(err_depth.mean()),
                            "depth_max_abs_error": float(err_depth.max())})
            log(f"render study N={n} k={k}: rgb error mean {err_rgb.mean():.4f} max "
                f"{err_rgb.max():.3f}, depth mean {err_depth.mean():.4f}, "
                f"{np.median(times) * 1e3:.1f} ms")
    return {"rays": int(o.shape[0]), "image_size": size, "results": results}
